//! The default checkpoint, compiled into the binary so the server starts with
//! no files. It is UNTRAINED (`"trained": false` in its config).

use rth_models::CheckpointFiles;

pub fn default_checkpoint() -> CheckpointFiles {
    CheckpointFiles {
        config: include_bytes!("../../models/checkpoints/rth-tiny-untrained/config.json").to_vec(),
        weights: include_bytes!("../../models/checkpoints/rth-tiny-untrained/model.safetensors")
            .to_vec(),
        tokenizer: include_bytes!("../../models/checkpoints/rth-tiny-untrained/tokenizer.json")
            .to_vec(),
    }
}
