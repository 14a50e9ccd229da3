//! What the fuzz targets share: the shipped policy, loaded once, and the
//! checks the server runs on a step before the model sees it.

use std::sync::OnceLock;

use rth_models::Policy;
use rth_server::validation::{check_fields, FrameInput, RawStep};

pub fn policy() -> &'static Policy {
    static POLICY: OnceLock<Policy> = OnceLock::new();
    POLICY.get_or_init(|| {
        rth_models::load_policy_dir(
            rth_models::DEFAULT_CHECKPOINT_DIR.as_ref(),
            &candle_core::Device::Cpu,
        )
        .expect("the shipped checkpoint loads")
    })
}

/// Field checks, then the frame, as `validate_step` does them.
pub fn check_step(raw: RawStep) {
    if check_fields(policy(), &raw).is_err() {
        return;
    }
    if let Some(frame) = &raw.frame {
        check_frame(frame);
    }
}

/// Decodes and resizes a frame; an accepted one must have the model's input shape.
pub fn check_frame(frame: &FrameInput) {
    if let Ok(pixels) = policy().frame_pixels(frame.as_frame()) {
        let size = policy().config.image_size;
        assert_eq!(pixels.dims(), [3, size, size]);
    }
}
