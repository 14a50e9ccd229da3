"""rth thin clients. `rth_client.sim` is a headless MuJoCo tabletop with language
tasks; `rth_client.experts` holds scripted experts for them. Importing the
package registers the tabletop as the Gymnasium environment `rth/Tabletop-v0`
(`rth_client.gym_env`)."""

import gymnasium as _gym

if "rth/Tabletop-v0" not in _gym.registry:
    _gym.register(id="rth/Tabletop-v0", entry_point="rth_client.gym_env:TabletopGymEnv")
