//! The default checkpoint, compiled into the binary so the server starts with
//! no files: `rth-tabletop`, the RT-H policy trained on the simulator's five
//! tasks (`models/checkpoints/rth-tabletop/README.md` is its model card).

use rth_models::CheckpointFiles;

pub fn default_checkpoint() -> CheckpointFiles {
    CheckpointFiles {
        config: include_bytes!("../../models/checkpoints/rth-tabletop/config.json").to_vec(),
        weights: include_bytes!("../../models/checkpoints/rth-tabletop/model.safetensors").to_vec(),
        tokenizer: include_bytes!("../../models/checkpoints/rth-tabletop/tokenizer.json").to_vec(),
    }
}
