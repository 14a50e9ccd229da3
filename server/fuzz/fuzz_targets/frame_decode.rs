//! Camera frames: JPEG/PNG bytes, or raw RGB8 with a claimed width and height.
#![no_main]

use libfuzzer_sys::fuzz_target;
use rth_server::validation::FrameInput;
use rth_server_fuzz::check_frame;

fuzz_target!(|data: &[u8]| {
    // The first byte picks the kind; raw frames take 2 + 2 bytes of size.
    let frame = match data.split_first() {
        Some((kind, rest)) if kind % 2 == 1 && rest.len() >= 4 => FrameInput::Raw {
            width: u16::from_le_bytes([rest[0], rest[1]]).into(),
            height: u16::from_le_bytes([rest[2], rest[3]]).into(),
            data: rest[4..].to_vec(),
        },
        Some((_, rest)) => FrameInput::Encoded(rest.to_vec()),
        None => return,
    };
    check_frame(&frame);
});
