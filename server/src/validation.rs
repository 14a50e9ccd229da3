//! Raw requests from either API become [`ValidStep`]s here: every field is
//! checked (with an error naming it) and the frame is decoded and resized
//! once (a large frame on a blocking thread). Nothing downstream re-checks.

use std::sync::Arc;

use candle_core::Tensor;
use rth_models::config::MotionTarget;
use rth_models::{Frame, Policy};

use crate::error::ServeError;

pub const MAX_ID_LEN: usize = 128;
pub const MAX_TASK_BYTES: usize = 1000;
pub const MAX_PERIOD: u32 = 10_000;
/// Highest step index a resumed session may carry: 3,500 years of steps at 10 Hz,
/// and far enough from `u64::MAX` that counting on from it cannot overflow.
pub const MAX_STEP_INDEX: u64 = 1 << 40;

/// A frame as received, kept for the correction recording.
#[derive(Debug, Clone)]
pub enum FrameInput {
    Encoded(Vec<u8>),
    Raw {
        data: Vec<u8>,
        width: u32,
        height: u32,
    },
}

impl FrameInput {
    pub fn as_frame(&self) -> Frame<'_> {
        match self {
            FrameInput::Encoded(bytes) => Frame::Encoded(bytes),
            FrameInput::Raw {
                data,
                width,
                height,
            } => Frame::Rgb8 {
                data,
                width: *width,
                height: *height,
            },
        }
    }

    /// (format, width, height) as the recording stores them.
    pub fn describe(&self) -> (&'static str, u32, u32) {
        match self {
            FrameInput::Encoded(b) if b.starts_with(&[0xff, 0xd8]) => ("jpeg", 0, 0),
            FrameInput::Encoded(_) => ("png", 0, 0),
            FrameInput::Raw { width, height, .. } => ("rgb8", *width, *height),
        }
    }

    pub fn into_bytes(self) -> Vec<u8> {
        match self {
            FrameInput::Encoded(b) => b,
            FrameInput::Raw { data, .. } => data,
        }
    }
}

/// Every mode's [`Mode::name`].
pub const MODE_NAMES: &[&str] = &["async", "sync", "fixed_frequency", "flat"];

/// How a step uses the two queries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Async,
    Sync,
    FixedFrequency(u32),
    Flat,
}

impl Mode {
    /// A request's mode: `None` when it names none (the empty name), which
    /// [`check_fields`] resolves to the checkpoint's [`Mode::default_for`].
    pub fn parse_requested(name: &str, period: u64) -> Result<Option<Self>, ServeError> {
        if name.is_empty() {
            return Ok(None);
        }
        Self::parse(name, period).map(Some)
    }

    /// From a mode name and a period (for fixed frequency).
    pub fn parse(name: &str, period: u64) -> Result<Self, ServeError> {
        let mode = match name {
            "async" => Mode::Async,
            "sync" => Mode::Sync,
            "flat" => Mode::Flat,
            "fixed_frequency" => Mode::FixedFrequency(u32::try_from(period).unwrap_or(u32::MAX)),
            other => {
                return Err(ServeError::invalid(
                    "mode",
                    format!("unknown mode {other:?}; use async, sync, fixed_frequency or flat"),
                ))
            }
        };
        mode.check_period()
    }

    /// The mode a step that names none runs in: sync for a checkpoint whose
    /// motion query was trained on the frame's own step (`--motion-target
    /// current`: its answer is stale one step later), async otherwise.
    pub fn default_for(policy: &Policy) -> Self {
        match policy.motion_target() {
            MotionTarget::Current => Mode::Sync,
            MotionTarget::Next => Mode::Async,
        }
    }

    fn check_period(self) -> Result<Self, ServeError> {
        if let Mode::FixedFrequency(p) = self {
            if p == 0 || p > MAX_PERIOD {
                return Err(ServeError::invalid(
                    "period",
                    format!("fixed_frequency needs a period in 1..={MAX_PERIOD}, got {p}"),
                ));
            }
        }
        Ok(self)
    }

    pub fn name(self) -> &'static str {
        match self {
            Mode::Async => "async",
            Mode::Sync => "sync",
            Mode::FixedFrequency(_) => "fixed_frequency",
            Mode::Flat => "flat",
        }
    }
}

/// State a client carries from one replica to another.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ResumeState {
    pub step_index: u64,
    pub next_motion: String,
    pub episode_id: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub correction: Option<ResumeCorrection>,
}

/// An active correction as it travels in [`ResumeState`]; 0 means no limit.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ResumeCorrection {
    pub motion: String,
    #[serde(default)]
    pub steps_left: u32,
    #[serde(default)]
    pub seconds_left: f64,
}

/// A step request off the wire, before checking.
pub struct RawStep {
    pub session_id: String,
    pub episode_id: String,
    pub task: String,
    pub frame: Option<FrameInput>,
    /// `None`: the request named no mode.
    pub mode: Option<Mode>,
    pub client_time_unix_us: u64,
    pub resume: Option<ResumeState>,
    pub state: Vec<f32>,
    /// A teleoperator's action for this step (empty: the policy drives).
    pub operator_action: Vec<f32>,
}

/// A checked step: ids and task bounded, frame decoded into model pixels.
pub struct ValidStep {
    pub session_id: String,
    pub episode_id: String,
    pub task: String,
    pub frame: FrameInput,
    pub pixels: Tensor,
    /// The robot state, checked against what the model reads.
    pub state: Vec<f32>,
    pub mode: Mode,
    pub client_time_unix_us: u64,
    pub resume: Option<ResumeState>,
    /// The action a teleoperator executes instead of the policy's, checked
    /// against the action space.
    pub operator_action: Option<Vec<f32>>,
}

pub fn check_id(field: &'static str, id: &str, required: bool) -> Result<(), ServeError> {
    if id.is_empty() {
        if required {
            return Err(ServeError::invalid(field, "is empty"));
        }
        return Ok(());
    }
    if id.len() > MAX_ID_LEN {
        return Err(ServeError::invalid(
            field,
            format!("is longer than {MAX_ID_LEN} bytes"),
        ));
    }
    if !id
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || b"._:-".contains(&b))
    {
        return Err(ServeError::invalid(
            field,
            "may contain only letters, digits and . _ : -",
        ));
    }
    Ok(())
}

pub fn check_task(task: &str) -> Result<(), ServeError> {
    if task.trim().is_empty() {
        return Err(ServeError::invalid("task", "is empty"));
    }
    if task.len() > MAX_TASK_BYTES {
        return Err(ServeError::invalid(
            "task",
            format!(
                "is {} bytes, at most {MAX_TASK_BYTES} are accepted",
                task.len()
            ),
        ));
    }
    if task.chars().any(char::is_control) {
        return Err(ServeError::invalid("task", "contains control characters"));
    }
    Ok(())
}

/// Most robot state values a request may carry.
pub const MAX_STATE_VALUES: usize = 64;

/// Checks a request's robot state: finite values, and exactly what the model
/// reads when it reads one. A pixels-only model ignores the state.
pub fn check_state(policy: &Policy, state: &[f32]) -> Result<(), ServeError> {
    if policy.reads_state() && state.is_empty() {
        return Err(ServeError::invalid(
            "state",
            format!(
                "is missing: the model reads the robot state ({})",
                policy.config.state_names.join(", ")
            ),
        ));
    }
    if state.len() > MAX_STATE_VALUES {
        return Err(ServeError::invalid(
            "state",
            format!("has {} values, more than {MAX_STATE_VALUES}", state.len()),
        ));
    }
    if let Some(i) = state.iter().position(|v| !v.is_finite()) {
        return Err(ServeError::invalid(
            "state",
            format!("value {i} is not a finite number"),
        ));
    }
    policy
        .check_state(state)
        .map_err(|e| ServeError::from_model("state", e))
}

/// Checks a teleoperator's action: one finite value per action dimension,
/// each within the dimension's range.
pub fn check_operator_action(policy: &Policy, action: &[f32]) -> Result<(), ServeError> {
    let dims = &policy.config.action_space.dims;
    if action.len() != dims.len() {
        return Err(ServeError::invalid(
            "operator_action",
            format!(
                "has {} values; the action space has {} dimensions",
                action.len(),
                dims.len()
            ),
        ));
    }
    for (i, (v, d)) in action.iter().zip(dims).enumerate() {
        if !(v.is_finite() && (d.low..=d.high).contains(v)) {
            return Err(ServeError::invalid(
                "operator_action",
                format!(
                    "value {i} ({}) is {v}, outside {}..={}",
                    d.name.name(),
                    d.low,
                    d.high
                ),
            ));
        }
    }
    Ok(())
}

pub fn check_step_index(index: u64) -> Result<(), ServeError> {
    if index > MAX_STEP_INDEX {
        return Err(ServeError::invalid(
            "resume.step_index",
            format!("{index} is past the highest step index, {MAX_STEP_INDEX}"),
        ));
    }
    Ok(())
}

/// Frames decoded at once: one per core, so a burst of large frames queues
/// here instead of taking every core from the model thread.
fn decode_slots() -> &'static tokio::sync::Semaphore {
    static SLOTS: std::sync::OnceLock<tokio::sync::Semaphore> = std::sync::OnceLock::new();
    SLOTS.get_or_init(|| {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        tokio::sync::Semaphore::new(cores)
    })
}

/// Frames of at most this many pixels are decoded on the request's own task:
/// a 96×96 PNG decodes and resizes in about 0.1 ms on this project's machine
/// kind (`cargo bench -p rth-server --bench load`), less than handing it to a
/// blocking thread and back costs when that thread has been idle.
const INLINE_DECODE_PIXELS: u64 = 128 * 128;

/// Decodes and resizes a frame: a small one in place, a larger one on a
/// blocking thread, at most one per core at a time.
pub async fn frame_pixels(
    policy: &Arc<Policy>,
    frame: FrameInput,
) -> Result<(FrameInput, Tensor), ServeError> {
    let small = rth_models::image_input::frame_pixels_stated(frame.as_frame())
        .is_some_and(|pixels| pixels <= INLINE_DECODE_PIXELS);
    if small {
        let pixels = policy
            .frame_pixels(frame.as_frame())
            .map_err(|e| ServeError::from_model("frame", e))?;
        return Ok((frame, pixels));
    }
    let policy = policy.clone();
    let _slot = decode_slots()
        .acquire()
        .await
        .map_err(|_| ServeError::Internal("decode slots closed".into()))?;
    tokio::task::spawn_blocking(move || {
        let pixels = policy.frame_pixels(frame.as_frame());
        (frame, pixels)
    })
    .await
    .map_err(|e| ServeError::Internal(format!("frame decoding task failed: {e}")))
    .and_then(|(frame, pixels)| {
        Ok((
            frame,
            pixels.map_err(|e| ServeError::from_model("frame", e))?,
        ))
    })
}

/// Checks every field of a step but the frame; returns the checked mode (the
/// checkpoint's default when the step names none).
pub fn check_fields(policy: &Policy, raw: &RawStep) -> Result<Mode, ServeError> {
    check_id("session_id", &raw.session_id, true)?;
    check_id("episode_id", &raw.episode_id, false)?;
    check_task(&raw.task)?;
    let mode = raw
        .mode
        .unwrap_or_else(|| Mode::default_for(policy))
        .check_period()?;
    if let Some(r) = &raw.resume {
        check_id("resume.episode_id", &r.episode_id, false)?;
        check_step_index(r.step_index)?;
        if !r.next_motion.is_empty() {
            policy
                .labeler
                .parse(&r.next_motion)
                .map_err(|e| ServeError::invalid("resume.next_motion", e.to_string()))?;
        }
    }
    check_state(policy, &raw.state)?;
    if !raw.operator_action.is_empty() {
        check_operator_action(policy, &raw.operator_action)?;
    }
    Ok(mode)
}

pub async fn validate_step(policy: &Arc<Policy>, raw: RawStep) -> Result<ValidStep, ServeError> {
    let mode = check_fields(policy, &raw)?;
    let frame = raw
        .frame
        .ok_or_else(|| ServeError::invalid("frame", "is missing"))?;
    let (frame, pixels) = frame_pixels(policy, frame).await?;
    Ok(ValidStep {
        session_id: raw.session_id,
        episode_id: raw.episode_id,
        task: raw.task,
        frame,
        pixels,
        state: raw.state,
        mode,
        client_time_unix_us: raw.client_time_unix_us,
        resume: raw.resume,
        operator_action: Some(raw.operator_action).filter(|a| !a.is_empty()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mode_names_lists_every_mode() {
        let modes = [Mode::Async, Mode::Sync, Mode::FixedFrequency(2), Mode::Flat];
        let names: Vec<&str> = modes.iter().map(|m| m.name()).collect();
        assert_eq!(names, MODE_NAMES);
    }

    #[test]
    fn ids_and_tasks_are_bounded() {
        assert!(check_id("session_id", "robot-7.arm:left_1", true).is_ok());
        assert!(check_id("session_id", "", true)
            .unwrap_err()
            .to_string()
            .contains("session_id"));
        assert!(check_id("session_id", "a b", true).is_err());
        assert!(check_id("episode_id", "", false).is_ok());
        assert!(check_task("pick the red cube").is_ok());
        assert!(check_task("   ").is_err());
        assert!(check_task(&"x".repeat(10_000))
            .unwrap_err()
            .to_string()
            .contains("task"));
        assert!(check_task("pick\u{0}").is_err());
    }

    #[test]
    fn resumed_step_indexes_are_bounded() {
        assert!(check_step_index(0).is_ok() && check_step_index(MAX_STEP_INDEX).is_ok());
        let err = check_step_index(u64::MAX).unwrap_err().to_string();
        assert!(err.contains("resume.step_index"), "{err}");
    }

    fn policy(dir: &str) -> Policy {
        rth_models::load_policy_dir(dir.as_ref(), &candle_core::Device::Cpu).unwrap()
    }

    /// An untrained tiny model that reads the simulator's five state values.
    fn policy_reading_state() -> Policy {
        let dir = tempfile::tempdir().unwrap();
        let names = ["hand_x", "hand_y", "hand_z", "hand_yaw", "gripper"];
        let opts = rth_models::InitOptions {
            name: "reads-state".into(),
            preset: "tiny".into(),
            action_space: rth_models::ActionSpace::tabletop(),
            seed: 0,
            storage: candle_core::DType::F32,
            state_names: names.map(String::from).to_vec(),
            keypoints: 0,
        };
        rth_models::init_checkpoint(dir.path(), &opts).unwrap();
        policy(dir.path().to_str().unwrap())
    }

    #[test]
    fn a_state_must_be_finite_and_what_the_model_reads() {
        let message = |p: &Policy, state: &[f32]| check_state(p, state).unwrap_err().to_string();
        let pixels_only = policy(rth_models::UNTRAINED_CHECKPOINT_DIR);
        assert!(check_state(&pixels_only, &[]).is_ok());
        assert!(
            check_state(&pixels_only, &[1.0, 2.0]).is_ok(),
            "ignored, any length"
        );
        assert!(message(&pixels_only, &[0.0, f32::NAN]).contains("state: value 1 is not a finite"));
        assert!(message(&pixels_only, &[0.0; 65]).contains("more than 64"));

        let reads = policy_reading_state();
        assert!(check_state(&reads, &[0.0, 0.0, 0.25, 0.0, -1.0]).is_ok());
        assert!(message(&reads, &[])
            .contains("state: is missing: the model reads the robot state (hand_x,"));
        assert!(
            message(&reads, &[0.0; 3]).contains("state: has 3 values; the model reads 5: hand_x")
        );
        assert!(message(&reads, &[0.0, 0.0, f32::INFINITY, 0.0, 0.0]).contains("value 2"));
    }

    fn png(width: u32, height: u32) -> Vec<u8> {
        let img = image::RgbImage::from_fn(width, height, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    #[tokio::test]
    async fn small_frames_decode_in_place_and_large_ones_on_a_blocking_thread_alike() {
        let policy = Arc::new(policy(rth_models::UNTRAINED_CHECKPOINT_DIR));
        // Either side of the in-place limit, and one that cannot be read at all.
        for (width, height) in [(96, 96), (128, 128), (129, 128), (640, 480)] {
            let bytes = png(width, height);
            assert_eq!(
                rth_models::image_input::frame_pixels_stated(Frame::Encoded(&bytes))
                    .is_some_and(|p| p <= INLINE_DECODE_PIXELS),
                width * height <= 128 * 128
            );
            let expected = policy.frame_pixels(Frame::Encoded(&bytes)).unwrap();
            let (kept, pixels) = frame_pixels(&policy, FrameInput::Encoded(bytes.clone()))
                .await
                .unwrap();
            assert_eq!(kept.into_bytes(), bytes);
            let diff = rth_models::nn::max_abs_diff(&pixels, &expected).unwrap();
            assert_eq!(diff, 0.0, "{width}x{height}");
        }
        let err = frame_pixels(&policy, FrameInput::Encoded(b"not an image".to_vec()))
            .await
            .unwrap_err()
            .to_string();
        assert!(err.contains("frame"), "{err}");
    }

    #[test]
    fn a_step_naming_no_mode_runs_in_the_checkpoints_default() {
        let next_target = policy(rth_models::UNTRAINED_CHECKPOINT_DIR);
        assert_eq!(Mode::default_for(&next_target), Mode::Async);
        let current_target = policy(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../models/checkpoints/rth-tabletop-motion-current"
        ));
        assert_eq!(Mode::default_for(&current_target), Mode::Sync);

        let raw = |mode| RawStep {
            session_id: "robot-1".into(),
            episode_id: String::new(),
            task: "pick the red cube".into(),
            frame: None,
            mode,
            client_time_unix_us: 0,
            resume: None,
            state: vec![0.0, 0.0, 0.25, 0.0, -1.0],
            operator_action: vec![],
        };
        assert_eq!(
            check_fields(&current_target, &raw(None)).unwrap(),
            Mode::Sync
        );
        assert_eq!(
            check_fields(&current_target, &raw(Some(Mode::Async))).unwrap(),
            Mode::Async,
            "a named mode is kept"
        );
        assert_eq!(check_fields(&next_target, &raw(None)).unwrap(), Mode::Async);
    }

    #[test]
    fn modes_parse_and_check_their_period() {
        assert_eq!(Mode::parse_requested("", 0).unwrap(), None);
        assert_eq!(Mode::parse_requested("sync", 0).unwrap(), Some(Mode::Sync));
        assert!(Mode::parse("", 0).unwrap_err().to_string().contains("mode"));
        assert_eq!(
            Mode::parse("fixed_frequency", 4).unwrap(),
            Mode::FixedFrequency(4)
        );
        assert!(Mode::parse("fixed_frequency", 0)
            .unwrap_err()
            .to_string()
            .contains("period"));
        assert!(Mode::parse("turbo", 0)
            .unwrap_err()
            .to_string()
            .contains("mode"));
    }
}
