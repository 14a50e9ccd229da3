//! What the server benchmarks send: the fixture frame of the tabletop scene
//! with the robot at its home pose.

use rth_proto::v1 as pb;

/// The simulator's home pose as robot state (hand_x, hand_y, hand_z, hand_yaw, gripper),
/// which the embedded checkpoint reads beside each frame.
pub const HOME_STATE: [f32; 5] = [0.0, 0.0, 0.25, 0.0, -1.0];
pub const FRAME: &[u8] = include_bytes!("../../../models/tests/fixtures/tabletop.png");

/// A step of `session` (in `episode`; empty for the session's current one)
/// on the fixture frame, task "pick the red cube".
pub fn step_request(session: &str, episode: &str, mode: pb::QueryingMode) -> pb::StepRequest {
    pb::StepRequest {
        session_id: session.into(),
        episode_id: episode.into(),
        task: "pick the red cube".into(),
        frame: Some(pb::Frame {
            image: Some(pb::frame::Image::Encoded(FRAME.to_vec())),
        }),
        mode: mode as i32,
        state: HOME_STATE.to_vec(),
        ..Default::default()
    }
}
