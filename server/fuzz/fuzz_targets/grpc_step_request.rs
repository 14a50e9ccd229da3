//! A protobuf `StepRequest`, decoded as tonic does, through every check but the model.
#![no_main]

use libfuzzer_sys::fuzz_target;
use prost::Message;
use rth_proto::v1::StepRequest;
use rth_server::grpc::raw_step;
use rth_server_fuzz::check_step;

fuzz_target!(|data: &[u8]| {
    let Ok(request) = StepRequest::decode(data) else {
        return;
    };
    if let Ok(raw) = raw_step(request) {
        check_step(raw);
    }
});
