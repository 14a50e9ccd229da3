//! Offline evaluation on held-out demonstration steps (the paper's Table 1 on
//! our data): action MSE with the motion from each source, motion-query
//! accuracy, and the contextuality table of forced motions.
//!
//! MSE is over every action dimension after scaling each to [-1, 1] by its
//! range, so a gripper error and an arm error weigh the same.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

use candle_core::Device;
use rand::{rngs::StdRng, SeedableRng};
use serde::Serialize;

use crate::backend::ImageState;
use crate::config::MotionTarget;
use crate::decoding::QueryKind;
use crate::error::Result;
use crate::motion::{LanguageMotion, MotionComponent};
use crate::policy::Policy;
use crate::training::examples::{Augmentation, Examples};

/// Where an action query's motion comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum MotionSource {
    /// No motion: the flat RT-2 prompt.
    Flat,
    /// The motion query on the previous frame of the episode (as served in
    /// async mode; the first frame uses its own, as the server does at t = 0).
    PreviousFrame,
    /// The motion query on the same frame (sync mode).
    SameFrame,
    /// The step's labeled motion.
    Labeled,
    /// One motion for every step (contextuality).
    Forced(String),
}

/// A policy's answers on a set of steps.
#[derive(Debug, Clone)]
pub struct Answers {
    pub actions: Vec<Vec<f32>>,
    /// The motion each action query used (empty for flat).
    pub motions: Vec<String>,
}

const BATCH: usize = 16;

fn encode(policy: &Policy, examples: &Examples, idx: &[usize]) -> Result<Vec<Arc<ImageState>>> {
    let pixels = examples.pixels(
        idx,
        &policy.config.image,
        &Augmentation::NONE,
        &mut StdRng::seed_from_u64(0),
        &Device::Cpu,
    )?;
    policy.encode_pixels(&pixels, &examples.states(idx))
}

/// Motion queries on the frames `idx`; returns one phrase per frame.
pub fn predict_motions(policy: &Policy, examples: &Examples, idx: &[usize]) -> Result<Vec<String>> {
    let mut out = Vec::with_capacity(idx.len());
    for chunk in idx.chunks(BATCH) {
        let images = encode(policy, examples, chunk)?;
        let queries = chunk
            .iter()
            .zip(&images)
            .map(|(&i, img)| {
                Ok((
                    QueryKind::Motion,
                    img,
                    policy.motion_prompt(&examples.all[i].task)?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        for f in policy.run_queries(&queries)? {
            out.push(policy.motion_text(&f.tokens)?);
        }
    }
    Ok(out)
}

/// The step before `i` in its episode, or `i` itself for an episode's first step.
fn previous_step(examples: &Examples, i: usize) -> usize {
    let steps = &examples.episodes[examples.all[i].episode].steps;
    match steps.iter().position(|&s| s == i) {
        Some(k) if k > 0 => steps[k - 1],
        _ => i,
    }
}

/// Action queries on the steps `idx` with motions from `source`.
pub fn answer(
    policy: &Policy,
    examples: &Examples,
    idx: &[usize],
    source: &MotionSource,
) -> Result<Answers> {
    let motions: Vec<String> = match source {
        MotionSource::Flat => vec![String::new(); idx.len()],
        MotionSource::Labeled => idx
            .iter()
            .map(|&i| examples.all[i].motion.clone())
            .collect(),
        MotionSource::Forced(m) => vec![m.clone(); idx.len()],
        MotionSource::SameFrame => predict_motions(policy, examples, idx)?,
        MotionSource::PreviousFrame => {
            let prev: Vec<usize> = idx.iter().map(|&i| previous_step(examples, i)).collect();
            predict_motions(policy, examples, &prev)?
        }
    };
    let mut actions = Vec::with_capacity(idx.len());
    for (chunk, motion_chunk) in idx.chunks(BATCH).zip(motions.chunks(BATCH)) {
        let images = encode(policy, examples, chunk)?;
        let queries = chunk
            .iter()
            .zip(&images)
            .zip(motion_chunk)
            .map(|((&i, img), motion)| {
                let task = &examples.all[i].task;
                let prompt = match source {
                    MotionSource::Flat => policy.flat_prompt(task)?,
                    _ => policy.action_prompt(task, motion)?,
                };
                Ok((QueryKind::Action, img, prompt))
            })
            .collect::<Result<Vec<_>>>()?;
        for f in policy.run_queries(&queries)? {
            actions.push(policy.action_values(&f.tokens)?.1);
        }
    }
    Ok(Answers { actions, motions })
}

/// Mean squared error over all dimensions, each scaled to [-1, 1] by its range.
pub fn normalized_mse(policy: &Policy, predicted: &[Vec<f32>], truth: &[&[f32]]) -> f64 {
    let dims = &policy.actions.space().dims;
    let mut total = 0f64;
    let mut count = 0usize;
    for (p, t) in predicted.iter().zip(truth) {
        for ((a, b), d) in p.iter().zip(t.iter()).zip(dims) {
            let half = ((d.high - d.low) / 2.0) as f64;
            let e = (*a as f64 - *b as f64) / half;
            total += e * e;
            count += 1;
        }
    }
    if count == 0 {
        0.0
    } else {
        total / count as f64
    }
}

/// The leading (largest) component of a motion, or None for "stop".
fn dominant(motion: &LanguageMotion) -> Option<MotionComponent> {
    motion.components.first().copied()
}

/// The motion's directions as a set ("down and left" is "left and down").
fn directions(policy: &Policy, motion: &str) -> Option<Vec<MotionComponent>> {
    let mut components = policy.labeler.parse(motion).ok()?.components;
    components.sort();
    Some(components)
}

fn same_dominant(policy: &Policy, a: &str, b: &str) -> bool {
    match (policy.labeler.parse(a), policy.labeler.parse(b)) {
        (Ok(a), Ok(b)) => dominant(&a) == dominant(&b),
        _ => false,
    }
}

/// One row of the offline table.
#[derive(Debug, Clone, Serialize)]
pub struct MseRow {
    pub model: String,
    pub motion: String,
    pub mse: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct MotionAccuracy {
    /// Which step's motion the query was trained for (and is scored against).
    pub target: MotionTarget,
    /// Frame t's motion query against the labeled motion it was trained for
    /// (step t + 1's, or step t's for a `current` target).
    pub exact: f64,
    /// The same, comparing only the leading dimension and its sign.
    pub dominant: f64,
    /// How often the predicted motion differs between frame t − 1 and frame t:
    /// a query that ignores the image never changes its answer within a task.
    pub changes_between_frames: f64,
    /// How often the labels do (the target against the labeled motion one step before it).
    pub label_changes_between_frames: f64,
    /// `exact` on the steps where the labels change (a transition).
    pub exact_at_transitions: f64,
    /// `exact` on the steps where they do not.
    pub exact_within_motions: f64,
    /// Share of wrong answers that name the labeled motion one step before
    /// the target's: the query lags, continuing a motion the labels have left.
    pub wrong_answers_that_lag: f64,
    /// `exact` per task, with its scored steps.
    pub by_task: BTreeMap<String, TaskAccuracy>,
    /// The most frequent wrong answers, most frequent first.
    pub top_confusions: Vec<Confusion>,
}

#[derive(Debug, Clone, Serialize)]
pub struct TaskAccuracy {
    pub steps: usize,
    pub exact: f64,
}

/// The motion query answered `answer` on `steps` steps labeled `label`.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Confusion {
    pub label: String,
    pub answer: String,
    pub steps: usize,
}

/// How many wrong (label, answer) pairs the report lists.
const TOP_CONFUSIONS: usize = 8;

/// The `n` most frequent (label, answer) pairs of `wrong`, ties in name order.
fn most_frequent(wrong: &[(&str, &str)], n: usize) -> Vec<Confusion> {
    let mut counts: BTreeMap<(&str, &str), usize> = BTreeMap::new();
    for &pair in wrong {
        *counts.entry(pair).or_default() += 1;
    }
    let mut pairs: Vec<_> = counts.into_iter().collect();
    pairs.sort_by_key(|&(_, steps)| std::cmp::Reverse(steps));
    pairs
        .into_iter()
        .take(n)
        .map(|((label, answer), steps)| Confusion {
            label: label.into(),
            answer: answer.into(),
            steps,
        })
        .collect()
}

/// The motion query on the episodes' first frames. The arm starts at home in
/// every episode, so only where the objects are tells these frames apart: a
/// query that cannot locate them gives each task one answer.
#[derive(Debug, Clone, Serialize)]
pub struct FirstFrames {
    pub frames: usize,
    /// Predicted and labeled motions with the same directions (in any order).
    pub same_directions: f64,
    /// Distinct directions among the predictions, summed over tasks.
    pub distinct_predicted: usize,
    /// The same among the labels.
    pub distinct_labeled: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct OfflineReport {
    pub steps: usize,
    pub episodes: usize,
    pub rows: Vec<MseRow>,
    pub motion_accuracy: MotionAccuracy,
    pub first_frames: FirstFrames,
}

/// The first-frame probe over every episode of `examples`.
fn first_frames(policy: &Policy, examples: &Examples) -> Result<FirstFrames> {
    let firsts: Vec<usize> = (0..examples.all.len())
        .filter(|&i| examples.all[i].frame_index == 0)
        .collect();
    let predicted = predict_motions(policy, examples, &firsts)?;
    let mut same = 0;
    let mut predicted_by_task = std::collections::BTreeMap::<&str, BTreeSet<_>>::new();
    let mut labeled_by_task = std::collections::BTreeMap::<&str, BTreeSet<_>>::new();
    for (&i, p) in firsts.iter().zip(&predicted) {
        let ex = &examples.all[i];
        let (got, want) = (
            directions(policy, p),
            directions(policy, &ex.motion_query_target),
        );
        same += usize::from(got.is_some() && got == want);
        predicted_by_task.entry(&ex.task).or_default().insert(got);
        labeled_by_task.entry(&ex.task).or_default().insert(want);
    }
    Ok(FirstFrames {
        frames: firsts.len(),
        same_directions: same as f64 / firsts.len().max(1) as f64,
        distinct_predicted: predicted_by_task.values().map(BTreeSet::len).sum(),
        distinct_labeled: labeled_by_task.values().map(BTreeSet::len).sum(),
    })
}

/// The offline table: flat (if given) and RT-H with the motion from the
/// previous frame, the same frame, and the label; and motion accuracy.
pub fn offline_report(
    rth: &Policy,
    flat: Option<&Policy>,
    examples: &Examples,
    idx: &[usize],
) -> Result<OfflineReport> {
    let truth: Vec<&[f32]> = idx
        .iter()
        .map(|&i| examples.all[i].action.as_slice())
        .collect();
    let mut rows = vec![];
    if let Some(flat) = flat {
        let a = answer(flat, examples, idx, &MotionSource::Flat)?;
        rows.push(MseRow {
            model: flat.config.name.clone(),
            motion: "none (flat, RT-2)".into(),
            mse: normalized_mse(flat, &a.actions, &truth),
        });
    }
    for (source, label) in [
        (
            MotionSource::PreviousFrame,
            "predicted from the previous frame (async)",
        ),
        (
            MotionSource::SameFrame,
            "predicted from the same frame (sync)",
        ),
        (MotionSource::Labeled, "labeled (ground truth)"),
    ] {
        let a = answer(rth, examples, idx, &source)?;
        rows.push(MseRow {
            model: rth.config.name.clone(),
            motion: label.into(),
            mse: normalized_mse(rth, &a.actions, &truth),
        });
    }
    let predicted = predict_motions(rth, examples, idx)?;
    let prev: Vec<usize> = idx.iter().map(|&i| previous_step(examples, i)).collect();
    let predicted_before = predict_motions(rth, examples, &prev)?;
    let (mut exact, mut dom, mut changes, mut label_changes) = (0usize, 0usize, 0usize, 0usize);
    let (mut exact_at_transitions, mut lagging) = (0usize, 0usize);
    let mut wrong_pairs: Vec<(&str, &str)> = vec![];
    let mut by_task: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    let motion_target = rth.motion_target();
    for ((p, before), &i) in predicted.iter().zip(&predicted_before).zip(idx) {
        let ex = &examples.all[i];
        let want = &ex.motion_query_target;
        // The labeled motion one step before the target's.
        let earlier = match motion_target {
            MotionTarget::Next => &ex.motion,
            MotionTarget::Current => &examples.all[previous_step(examples, i)].motion,
        };
        let transition = earlier != want;
        exact += (p == want) as usize;
        exact_at_transitions += (transition && p == want) as usize;
        if p != want {
            wrong_pairs.push((want.as_str(), p.as_str()));
        }
        let task = by_task.entry(ex.task.clone()).or_default();
        task.0 += 1;
        task.1 += (p == want) as usize;
        lagging += (p != want && p == earlier) as usize;
        dom += same_dominant(rth, p, want) as usize;
        changes += (p != before) as usize;
        label_changes += transition as usize;
    }
    let share = |part: usize, whole: usize| part as f64 / whole.max(1) as f64;
    let n = idx.len().max(1) as f64;
    let first_frames = first_frames(rth, examples)?;
    let episodes: std::collections::BTreeSet<usize> =
        idx.iter().map(|&i| examples.all[i].episode).collect();
    Ok(OfflineReport {
        steps: idx.len(),
        episodes: episodes.len(),
        rows,
        motion_accuracy: MotionAccuracy {
            target: motion_target,
            exact: exact as f64 / n,
            dominant: dom as f64 / n,
            changes_between_frames: changes as f64 / n,
            label_changes_between_frames: label_changes as f64 / n,
            exact_at_transitions: share(exact_at_transitions, label_changes),
            exact_within_motions: share(exact - exact_at_transitions, idx.len() - label_changes),
            wrong_answers_that_lag: share(lagging, wrong_pairs.len()),
            by_task: by_task
                .into_iter()
                .map(|(task, (steps, right))| {
                    let exact = share(right, steps);
                    (task, TaskAccuracy { steps, exact })
                })
                .collect(),
            top_confusions: most_frequent(&wrong_pairs, TOP_CONFUSIONS),
        },
        first_frames,
    })
}

/// One forced motion's actions: mean and standard deviation per dimension,
/// and the share whose labeled leading dimension and sign are the motion's.
#[derive(Debug, Clone, Serialize)]
pub struct ForcedRow {
    pub motion: String,
    /// Whether the motion occurs in the training data at all.
    pub in_training_data: bool,
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub agreement: f64,
}

/// The paper's basic motions (appendix): one signed component each.
pub fn basic_motions(policy: &Policy) -> Vec<String> {
    policy
        .labeler
        .all_phrases()
        .into_iter()
        .filter(|p| {
            policy
                .labeler
                .parse(p)
                .map(|m| m.components.len() == 1)
                .unwrap_or(false)
        })
        .collect()
}

/// Forces each motion on the steps `idx` and summarizes the actions.
pub fn forced_motions(
    policy: &Policy,
    examples: &Examples,
    idx: &[usize],
    motions: &[String],
    seen: &std::collections::BTreeSet<String>,
) -> Result<Vec<ForcedRow>> {
    let dims = policy.actions.space().len();
    let mut rows = vec![];
    for motion in motions {
        let a = answer(policy, examples, idx, &MotionSource::Forced(motion.clone()))?;
        let n = a.actions.len().max(1) as f32;
        let mean: Vec<f32> = (0..dims)
            .map(|d| a.actions.iter().map(|v| v[d]).sum::<f32>() / n)
            .collect();
        let std: Vec<f32> = (0..dims)
            .map(|d| {
                (a.actions
                    .iter()
                    .map(|v| (v[d] - mean[d]).powi(2))
                    .sum::<f32>()
                    / n)
                    .sqrt()
            })
            .collect();
        let mut agree = 0usize;
        for action in &a.actions {
            let labeled = policy.labeler.label(action)?.to_string();
            agree += same_dominant(policy, &labeled, motion) as usize;
        }
        rows.push(ForcedRow {
            motion: motion.clone(),
            in_training_data: seen.iter().any(|s| {
                policy
                    .labeler
                    .parse(s)
                    .map(|m| {
                        let forced = policy.labeler.parse(motion).ok();
                        forced.is_some_and(|f| m.components.contains(&f.components[0]))
                    })
                    .unwrap_or(false)
            }),
            mean,
            std,
            agreement: agree as f64 / n as f64,
        });
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_most_frequent_confusions_come_first_and_ties_in_name_order() {
        let wrong = [
            ("move arm up", "move arm left"),
            ("stop", "close gripper"),
            ("move arm up", "move arm left"),
            ("move arm down", "stop"),
            ("move arm up", "move arm left"),
            ("stop", "close gripper"),
        ];
        let pair = |label: &str, answer: &str, steps| Confusion {
            label: label.into(),
            answer: answer.into(),
            steps,
        };
        assert_eq!(
            most_frequent(&wrong, 2),
            vec![
                pair("move arm up", "move arm left", 3),
                pair("stop", "close gripper", 2)
            ]
        );
        assert_eq!(most_frequent(&wrong, 8).len(), 3);
        assert_eq!(
            most_frequent(&wrong, 8)[2],
            pair("move arm down", "stop", 1)
        );
    }
}
