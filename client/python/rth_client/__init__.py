"""rth thin clients. `rth_client.sim` is a headless MuJoCo tabletop with language
tasks; `rth_client.experts` holds scripted experts for them."""
