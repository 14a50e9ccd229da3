//! Training examples from the server's correction recordings, for learning
//! from corrections (RT-H paper, section 3.4 and the appendix on
//! interventions):
//!
//! - RT-H-Intervene trains the motion query on language corrections. With
//!   asynchronous querying the motion query's answer for a frame is the motion
//!   of the *next* step (as in the demonstrations), so by default a corrected
//!   frame is labeled with the correction of the step after it when that step
//!   was corrected too, and with its own correction otherwise
//!   ([`MotionLabels::NextStep`]); [`MotionLabels::Steered`] labels every frame
//!   with the correction that steered it.
//! - RT-H-InterveneAction also trains the action query on those steps, on the
//!   action the robot executed under the correction.
//! - flat-IWR trains the flat action query on teleoperated steps, on the
//!   operator's action.
//!
//! Only steps of episodes whose robot reported success are used, and a
//! recording made with another checkpoint or action space is refused.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use image::imageops::FilterType;
use serde::{Deserialize, Serialize};

use crate::config::{CorrectionData, MotionTarget};
use crate::corrections::{read_corrections, CorrectionKind, CorrectionRecord};
use crate::error::{ModelError, Result};
use crate::image_input::{decode_frame, Frame};
use crate::policy::Policy;
use crate::training::examples::{EpisodeInfo, Example, Examples};

/// Which queries learn from the corrected steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CorrectionQueries {
    /// RT-H-Intervene: the motion query only.
    Motion,
    /// RT-H-InterveneAction: the motion and action queries, at equal rates.
    MotionAndAction,
    /// flat-IWR: the (flat) action query.
    Action,
}

impl CorrectionQueries {
    pub fn parse(text: &str) -> Result<Self> {
        match text {
            "motion" => Ok(Self::Motion),
            "motion,action" | "motion-action" => Ok(Self::MotionAndAction),
            "action" => Ok(Self::Action),
            other => Err(ModelError::InvalidConfig(format!(
                "--correction-queries {other:?}: use motion, motion,action or action"
            ))),
        }
    }

    pub fn motion(self) -> bool {
        matches!(self, Self::Motion | Self::MotionAndAction)
    }

    pub fn action(self) -> bool {
        matches!(self, Self::Action | Self::MotionAndAction)
    }

    /// Training queries one corrected step contributes.
    pub fn per_step(self) -> usize {
        usize::from(self.motion()) + usize::from(self.action())
    }

    /// The kind of correction these queries learn from: language for the
    /// motion query, teleoperation for the flat action query.
    pub fn kind(self) -> CorrectionKind {
        match self {
            Self::Motion | Self::MotionAndAction => CorrectionKind::Language,
            Self::Action => CorrectionKind::Teleop,
        }
    }
}

fn refuse(path: &Path, reason: String) -> ModelError {
    ModelError::Dataset {
        path: path.to_path_buf(),
        reason,
    }
}

/// Which correction labels a corrected frame for the motion query.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MotionLabels {
    /// The correction of the next step, when it was corrected (else its own).
    NextStep,
    /// The correction that steered the frame's own step.
    Steered,
}

impl MotionLabels {
    /// The labels that match what the motion query learns: the next step's
    /// correction for a `next` target, the frame's own for a `current` one.
    pub fn for_target(target: MotionTarget) -> Self {
        match target {
            MotionTarget::Next => Self::NextStep,
            MotionTarget::Current => Self::Steered,
        }
    }

    pub fn parse(text: &str) -> Result<Self> {
        match text {
            "next" | "next_step" => Ok(Self::NextStep),
            "steered" => Ok(Self::Steered),
            other => Err(ModelError::InvalidConfig(format!(
                "--correction-labels {other:?}: use next or steered"
            ))),
        }
    }
}

/// Checks that `record` was served by `policy`'s checkpoint in its action space.
fn check_origin(path: &Path, record: &CorrectionRecord, policy: &Policy) -> Result<()> {
    let m = &record.meta;
    let at = format!(
        "the step of session {:?}, episode {:?}, step {}",
        m.session_id, m.episode_id, m.step_index
    );
    let names = policy.actions.space().names();
    if m.action_names.is_empty() || m.checkpoint.is_empty() {
        return Err(refuse(
            path,
            format!("{at} does not record its checkpoint and action space (an older server wrote it), so it cannot be checked against this run"),
        ));
    }
    if m.action_names
        .iter()
        .map(String::as_str)
        .ne(names.iter().copied())
    {
        return Err(refuse(
            path,
            format!(
                "{at} has action_names {:?}; the checkpoint's action space is {names:?}",
                m.action_names
            ),
        ));
    }
    if m.checkpoint != policy.config.name {
        return Err(refuse(
            path,
            format!(
                "{at} was served by checkpoint {:?}; this run starts from {:?} (learn from corrections of the policy that made them)",
                m.checkpoint, policy.config.name
            ),
        ));
    }
    Ok(())
}

/// The recorded frame as `size`² RGB8 pixels.
fn frame_pixels(path: &Path, record: &CorrectionRecord, size: usize) -> Result<Vec<u8>> {
    let m = &record.meta;
    let frame = match m.frame_format.as_str() {
        "rgb8" => Frame::Rgb8 {
            data: &record.frame,
            width: m.frame_width,
            height: m.frame_height,
        },
        _ => Frame::Encoded(&record.frame),
    };
    let img = decode_frame(frame).map_err(|e| {
        refuse(
            path,
            format!(
                "the frame of episode {:?}, step {}: {e}",
                m.episode_id, m.step_index
            ),
        )
    })?;
    let img = if img.width() as usize == size && img.height() as usize == size {
        img
    } else {
        image::imageops::resize(&img, size as u32, size as u32, FilterType::Triangle)
    };
    Ok(img.into_raw())
}

/// One corrected step as an example: its correction is the motion its action
/// query ran on, and `label` the motion query's target for its frame.
fn example(
    path: &Path,
    record: &CorrectionRecord,
    label: &str,
    policy: &Policy,
    queries: CorrectionQueries,
    episode: usize,
) -> Result<Example> {
    let m = &record.meta;
    let at = |what: String| {
        refuse(
            path,
            format!("episode {:?}, step {}: {what}", m.episode_id, m.step_index),
        )
    };
    let space_dims = policy.actions.space().names().len();
    let action_tokens = if queries.action() {
        if m.action.len() != space_dims {
            return Err(at(format!(
                "the executed action has {} values, the action space {space_dims}",
                m.action.len()
            )));
        }
        policy
            .actions
            .tokenize(&m.action)
            .map_err(|e| at(e.to_string()))?
            .iter()
            .map(|&b| policy.tokenizer.action_id(b))
            .collect()
    } else {
        vec![]
    };
    if policy.reads_state() && m.state.len() != policy.config.state_names.len() {
        return Err(at(format!(
            "the recorded state has {} values; the checkpoint reads {} ({})",
            m.state.len(),
            policy.config.state_names.len(),
            policy.config.state_names.join(", ")
        )));
    }
    let parse = |text: &str| {
        policy
            .labeler
            .parse(text)
            .map(|p| p.to_string())
            .map_err(|e| at(format!("correction {text:?}: {e}")))
    };
    let motion = parse(&m.correction)?;
    let action_prompt = policy.action_prompt(&m.task, &motion)?;
    let motion_query_target = parse(label)?;
    let mut motion_query_tokens = policy.tokenizer.encode(&motion_query_target)?;
    motion_query_tokens.push(policy.tokenizer.eos);
    Ok(Example {
        episode,
        frame_index: m.step_index as usize,
        pixels: frame_pixels(path, record, policy.config.image_size)?,
        state: m.state.clone(),
        objects: vec![],
        action: m.action.clone(),
        action_tokens,
        motion_prompt: policy.motion_prompt(&m.task)?,
        lagged_action_prompt: action_prompt.clone(),
        action_prompt,
        flat_prompt: policy.flat_prompt(&m.task)?,
        motion_query_tokens,
        motion_query_target,
        motion,
        task: m.task.clone(),
    })
}

/// The motion query's target for each of `records`' frames.
fn motion_targets<'a>(records: &[&'a CorrectionRecord], labels: MotionLabels) -> Vec<&'a str> {
    let by_step: HashMap<(&str, &str, u64), &str> = records
        .iter()
        .map(|r| {
            let m = &r.meta;
            let key = (m.session_id.as_str(), m.episode_id.as_str(), m.step_index);
            (key, m.correction.as_str())
        })
        .collect();
    records
        .iter()
        .map(|r| {
            let m = &r.meta;
            let next = (
                m.session_id.as_str(),
                m.episode_id.as_str(),
                m.step_index + 1,
            );
            match labels {
                MotionLabels::NextStep => by_step.get(&next).copied().unwrap_or(&m.correction),
                MotionLabels::Steered => &m.correction,
            }
        })
        .collect()
}

/// The usable corrected steps of `paths` as examples, with what each
/// recording gave.
pub fn load_corrections(
    paths: &[PathBuf],
    policy: &Policy,
    queries: CorrectionQueries,
    labels: MotionLabels,
) -> Result<(Examples, Vec<CorrectionData>)> {
    let mut out = Examples {
        all: vec![],
        episodes: vec![],
        sources: vec![],
        image_size: policy.config.image_size,
    };
    let mut summary = vec![];
    for (d, path) in paths.iter().enumerate() {
        if !path.is_file() {
            return Err(refuse(path, "no such correction recording".into()));
        }
        let log = read_corrections(path)?;
        let (kept, unsuccessful_steps) = log.successful_steps();
        let (usable, other): (Vec<_>, Vec<_>) = kept
            .into_iter()
            .partition(|r| r.meta.kind == queries.kind());
        let targets = motion_targets(&usable, labels);
        let mut episodes: HashMap<(&str, &str), usize> = HashMap::new();
        for (record, label) in usable.iter().zip(targets) {
            check_origin(path, record, policy)?;
            let key = (
                record.meta.session_id.as_str(),
                record.meta.episode_id.as_str(),
            );
            let episode = *episodes.entry(key).or_insert_with(|| {
                out.episodes.push(EpisodeInfo {
                    dataset: d,
                    task: record.meta.task.clone(),
                    seed: -1,
                    steps: vec![],
                });
                out.episodes.len() - 1
            });
            out.episodes[episode].steps.push(out.all.len());
            out.all
                .push(example(path, record, label, policy, queries, episode)?);
        }
        summary.push(CorrectionData {
            path: path.display().to_string(),
            steps: usable.len(),
            episodes: episodes.len(),
            unsuccessful_steps,
            other_kind_steps: other.len(),
        });
    }
    if out.all.is_empty() {
        let kind = match queries.kind() {
            CorrectionKind::Language => "language corrections",
            CorrectionKind::Teleop => "teleoperated steps",
        };
        return Err(refuse(
            paths.first().map_or(Path::new(""), |p| p.as_path()),
            format!(
                "the recordings hold no {kind} from successful episodes to learn from: {summary:?}"
            ),
        ));
    }
    Ok((out, summary))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::corrections::CorrectionMeta;

    fn corrected(episode: &str, step: u64, correction: &str) -> CorrectionRecord {
        CorrectionRecord {
            meta: CorrectionMeta {
                session_id: "s".into(),
                episode_id: episode.into(),
                step_index: step,
                correction: correction.into(),
                ..Default::default()
            },
            frame: vec![],
        }
    }

    #[test]
    fn a_frame_is_labeled_with_the_next_steps_correction_when_there_is_one() {
        let records = [
            corrected("a", 3, "move arm left"),
            corrected("a", 4, "move arm down"),
            corrected("a", 5, "close gripper"),
            corrected("a", 9, "move arm up"), // the correction run ended at step 5
            corrected("b", 6, "move arm right"), // another episode's step 6
        ];
        let refs: Vec<&CorrectionRecord> = records.iter().collect();
        assert_eq!(
            motion_targets(&refs, MotionLabels::NextStep),
            [
                "move arm down",
                "close gripper",
                "close gripper",
                "move arm up",
                "move arm right"
            ]
        );
        let own: Vec<&str> = records.iter().map(|r| r.meta.correction.as_str()).collect();
        assert_eq!(motion_targets(&refs, MotionLabels::Steered), own);
    }
}
