//! The JSON body of `POST /v1/sessions/{id}/step`, through every check but the model.
#![no_main]

use libfuzzer_sys::fuzz_target;
use rth_server::http::StepJson;
use rth_server_fuzz::check_step;

fuzz_target!(|data: &[u8]| {
    let Ok(body) = serde_json::from_slice::<StepJson>(data) else {
        return;
    };
    if let Ok(raw) = body.into_raw("fuzz".into()) {
        check_step(raw);
    }
});
