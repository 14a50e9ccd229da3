//! An openpi msgpack observation, with the server's default keys.
#![no_main]

use libfuzzer_sys::fuzz_target;
use rth_server::openpi::codec::{parse_observation, ObservationKeys};
use rth_server_fuzz::check_frame;

fuzz_target!(|data: &[u8]| {
    let keys = ObservationKeys {
        image: vec!["observation/image".into(), "images/cam_high".into()],
        prompt: "prompt".into(),
        state: vec!["observation/state".into()],
    };
    if let Ok(observation) = parse_observation(data, &keys) {
        check_frame(&observation.frame);
    }
});
