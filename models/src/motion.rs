//! Language motions (paper, section 3.3): the automated labeler that turns an
//! action into a phrase such as "move arm forward and close gripper", and the
//! parser that turns a phrase back into the (dimension, sign) pairs it names.
//! This is the one implementation; the server, the CLI and data labeling all use it.

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::action::{ActionSpace, DimKind};
use crate::error::{ModelError, Result};

/// One dominant movement: a dimension and its direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct MotionComponent {
    pub dim: DimKind,
    pub positive: bool,
}

/// The verb phrase a component belongs to; components of one clause share it
/// ("move arm forward and left").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Clause {
    MoveArm,
    RotateArm,
    Gripper,
    MoveBase,
    TurnBase,
}

impl Clause {
    fn of(dim: DimKind) -> Option<Clause> {
        Some(match dim {
            DimKind::X | DimKind::Y | DimKind::Z => Clause::MoveArm,
            DimKind::Roll | DimKind::Pitch | DimKind::Yaw => Clause::RotateArm,
            DimKind::Gripper => Clause::Gripper,
            DimKind::BaseX => Clause::MoveBase,
            DimKind::BaseYaw => Clause::TurnBase,
            DimKind::Terminate => return None,
        })
    }

    fn head(self) -> &'static str {
        match self {
            Clause::MoveArm => "move arm",
            Clause::RotateArm => "rotate arm",
            Clause::Gripper => "gripper",
            Clause::MoveBase => "move base",
            Clause::TurnBase => "turn base",
        }
    }
}

/// Direction word of a component, signs as in the paper's table of action means.
fn direction_word(c: MotionComponent) -> &'static str {
    use DimKind::*;
    match (c.dim, c.positive) {
        (X | BaseX, true) => "forward",
        (X | BaseX, false) => "backward",
        (Y | BaseYaw, true) => "left",
        (Y | BaseYaw, false) => "right",
        (Z | Pitch, true) => "up",
        (Z | Pitch, false) => "down",
        (Roll, true) => "right",
        (Roll, false) => "left",
        (Yaw, true) => "clockwise",
        (Yaw, false) => "counterclockwise",
        (Gripper, true) => "close",
        (Gripper, false) => "open",
        (Terminate, _) => unreachable!("terminate is never a motion component"),
    }
}

/// The component a direction word names within a clause, if any.
fn component_for(clause: Clause, word: &str) -> Option<MotionComponent> {
    use DimKind::*;
    let (dim, positive) = match (clause, word) {
        (Clause::MoveArm, "forward") => (X, true),
        (Clause::MoveArm, "backward") => (X, false),
        (Clause::MoveArm, "left") => (Y, true),
        (Clause::MoveArm, "right") => (Y, false),
        (Clause::MoveArm, "up") => (Z, true),
        (Clause::MoveArm, "down") => (Z, false),
        (Clause::RotateArm, "right") => (Roll, true),
        (Clause::RotateArm, "left") => (Roll, false),
        (Clause::RotateArm, "up") => (Pitch, true),
        (Clause::RotateArm, "down") => (Pitch, false),
        (Clause::RotateArm, "clockwise") => (Yaw, true),
        (Clause::RotateArm, "counterclockwise") => (Yaw, false),
        (Clause::MoveBase, "forward") => (BaseX, true),
        (Clause::MoveBase, "backward") => (BaseX, false),
        (Clause::TurnBase, "left") => (BaseYaw, true),
        (Clause::TurnBase, "right") => (BaseYaw, false),
        _ => return None,
    };
    Some(MotionComponent { dim, positive })
}

/// Every word the grammar can produce; the model's vocabulary includes them all.
pub const MOTION_WORDS: &[&str] = &[
    "move",
    "rotate",
    "turn",
    "arm",
    "base",
    "gripper",
    "open",
    "close",
    "and",
    "forward",
    "backward",
    "left",
    "right",
    "up",
    "down",
    "clockwise",
    "counterclockwise",
    STOP_PHRASE,
];

/// The phrase for "no dimension above its small-action threshold".
pub const STOP_PHRASE: &str = "stop";

/// A language motion: dominant components in order of normalized magnitude.
/// An empty list is the stop motion.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LanguageMotion {
    pub components: Vec<MotionComponent>,
}

impl LanguageMotion {
    pub fn stop() -> Self {
        Self { components: vec![] }
    }

    pub fn is_stop(&self) -> bool {
        self.components.is_empty()
    }

    /// The components as a sorted set, for order-independent comparison.
    pub fn component_set(&self) -> Vec<MotionComponent> {
        let mut set = self.components.clone();
        set.sort();
        set
    }

    /// Parses a phrase of the grammar
    /// `stop | clause ("and" clause)*` with
    /// `clause = "move arm" dir ("and" dir)* | "rotate arm" dir ("and" dir)*
    ///         | ("open" | "close") "gripper" | "move base" dir | "turn base" dir`.
    /// Case and surrounding whitespace are ignored; anything else is an error
    /// that says what was wrong.
    pub fn parse(phrase: &str) -> Result<Self> {
        let lowered = phrase.trim().to_lowercase();
        let words: Vec<&str> = lowered.split_whitespace().collect();
        let fail = |reason: String| ModelError::InvalidMotion {
            phrase: phrase.to_string(),
            reason,
        };
        if words.is_empty() {
            return Err(fail("the phrase is empty".into()));
        }
        if words == [STOP_PHRASE] {
            return Ok(Self::stop());
        }
        let mut components: Vec<MotionComponent> = Vec::new();
        let mut seen_clauses: Vec<Clause> = Vec::new();
        let mut i = 0;
        loop {
            let (clause, consumed) = match (words.get(i).copied(), words.get(i + 1).copied()) {
                (Some("move"), Some("arm")) => (Clause::MoveArm, 2),
                (Some("rotate"), Some("arm")) => (Clause::RotateArm, 2),
                (Some("move"), Some("base")) => (Clause::MoveBase, 2),
                (Some("turn"), Some("base")) => (Clause::TurnBase, 2),
                (Some(g @ ("open" | "close")), Some("gripper")) => {
                    let c = MotionComponent {
                        dim: DimKind::Gripper,
                        positive: g == "close",
                    };
                    push_component(&mut components, c, &fail)?;
                    (Clause::Gripper, 2)
                }
                (Some(STOP_PHRASE), _) => {
                    return Err(fail("\"stop\" must stand alone".into()));
                }
                (Some(w), next) => {
                    return Err(fail(format!(
                        "expected a clause (\"move arm\", \"rotate arm\", \"open gripper\", \"close gripper\", \"move base\", \"turn base\") at {:?}",
                        next.map_or(w.to_string(), |n| format!("{w} {n}"))
                    )));
                }
                (None, _) => return Err(fail("the phrase ends with \"and\"".into())),
            };
            if seen_clauses.contains(&clause) {
                return Err(fail(format!("clause {:?} appears twice", clause.head())));
            }
            seen_clauses.push(clause);
            i += consumed;
            if clause != Clause::Gripper {
                // One or more directions, separated by "and".
                let mut first = true;
                loop {
                    let Some(&w) = words.get(i) else {
                        if first {
                            return Err(fail(format!("{:?} needs a direction", clause.head())));
                        }
                        break;
                    };
                    let Some(c) = component_for(clause, w) else {
                        if first {
                            return Err(fail(format!(
                                "{w:?} is not a direction of {:?}",
                                clause.head()
                            )));
                        }
                        break;
                    };
                    push_component(&mut components, c, &fail)?;
                    first = false;
                    i += 1;
                    match (words.get(i).copied(), words.get(i + 1).copied()) {
                        (Some("and"), Some(n)) if component_for(clause, n).is_some() => i += 1,
                        _ => break,
                    }
                }
            }
            match words.get(i).copied() {
                None => break,
                Some("and") => i += 1,
                Some(w) => {
                    return Err(fail(format!(
                        "unexpected word {w:?}; clauses are joined by \"and\""
                    )))
                }
            }
        }
        Ok(Self { components })
    }
}

fn push_component(
    components: &mut Vec<MotionComponent>,
    c: MotionComponent,
    fail: &dyn Fn(String) -> ModelError,
) -> Result<()> {
    if components.iter().any(|e| e.dim == c.dim) {
        return Err(fail(format!("dimension {} is named twice", c.dim.name())));
    }
    components.push(c);
    Ok(())
}

impl fmt::Display for LanguageMotion {
    /// Clauses in order of their strongest component; within a clause,
    /// directions in order of magnitude.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.is_stop() {
            return f.write_str(STOP_PHRASE);
        }
        let mut clauses: Vec<(Clause, Vec<MotionComponent>)> = Vec::new();
        for &c in &self.components {
            let clause = Clause::of(c.dim).expect("components never hold terminate");
            match clauses.iter_mut().find(|(k, _)| *k == clause) {
                Some((_, members)) => members.push(c),
                None => clauses.push((clause, vec![c])),
            }
        }
        let text: Vec<String> = clauses
            .iter()
            .map(|(clause, members)| {
                let dirs: Vec<&str> = members.iter().map(|&c| direction_word(c)).collect();
                match clause {
                    Clause::Gripper => format!("{} gripper", dirs[0]),
                    _ => format!("{} {}", clause.head(), dirs.join(" and ")),
                }
            })
            .collect();
        f.write_str(&text.join(" and "))
    }
}

/// Per-dimension labeling parameters: an action value `v` counts as movement
/// when `|v| / scale >= threshold`; components are ordered by `|v| / scale`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DimLabel {
    pub name: DimKind,
    pub scale: f32,
    pub threshold: f32,
}

/// The labeler's settings, stored in the checkpoint config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelerConfig {
    pub dims: Vec<DimLabel>,
    /// At most this many components per phrase (the strongest ones).
    pub max_components: usize,
}

impl LabelerConfig {
    /// Scales of half the range of each dimension, threshold 0.2 of that.
    pub fn for_space(space: &ActionSpace) -> Self {
        let dims = space
            .dims
            .iter()
            .filter(|d| d.name != DimKind::Terminate)
            .map(|d| DimLabel {
                name: d.name,
                scale: (d.high - d.low) / 2.0,
                threshold: 0.2,
            })
            .collect();
        Self {
            dims,
            max_components: 3,
        }
    }
}

/// The automated labeler of section 3.3, bound to one action space.
#[derive(Debug, Clone)]
pub struct MotionLabeler {
    space: ActionSpace,
    /// (index in the action vector, labeling parameters), one per motion dimension.
    dims: Vec<(usize, DimLabel)>,
    max_components: usize,
}

impl MotionLabeler {
    pub fn new(space: &ActionSpace, config: &LabelerConfig) -> Result<Self> {
        let bad = |m: String| Err(ModelError::InvalidConfig(m));
        if config.max_components == 0 {
            return bad("labeler.max_components must be at least 1".into());
        }
        let mut dims = Vec::new();
        for (i, d) in config.dims.iter().enumerate() {
            if !(d.scale.is_finite() && d.scale > 0.0) {
                return bad(format!(
                    "labeler.dims[{i}] ({}): scale must be > 0",
                    d.name.name()
                ));
            }
            if !(d.threshold.is_finite() && d.threshold >= 0.0) {
                return bad(format!(
                    "labeler.dims[{i}] ({}): threshold must be >= 0",
                    d.name.name()
                ));
            }
            if d.name == DimKind::Terminate {
                return bad(format!(
                    "labeler.dims[{i}]: terminate is not a motion dimension"
                ));
            }
            let Some(index) = space.index_of(d.name) else {
                return bad(format!(
                    "labeler.dims[{i}]: {} is not in the action space",
                    d.name.name()
                ));
            };
            if dims.iter().any(|(j, _)| *j == index) {
                return bad(format!(
                    "labeler.dims[{i}]: {} appears twice",
                    d.name.name()
                ));
            }
            dims.push((index, d.clone()));
        }
        for d in &space.dims {
            if d.name != DimKind::Terminate && !config.dims.iter().any(|l| l.name == d.name) {
                return bad(format!(
                    "labeler.dims has no entry for action dimension {}",
                    d.name.name()
                ));
            }
        }
        Ok(Self {
            space: space.clone(),
            dims,
            max_components: config.max_components,
        })
    }

    /// The motion an action vector shows.
    pub fn label(&self, action: &[f32]) -> Result<LanguageMotion> {
        if action.len() != self.space.len() {
            return Err(ModelError::InvalidAction(format!(
                "expected {} values ({}), got {}",
                self.space.len(),
                self.space.names().join(", "),
                action.len()
            )));
        }
        // Every dimension, also those the labeler does not read (terminate).
        if let Some((i, v)) = action.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(ModelError::InvalidAction(format!(
                "dimension {} is {v}, must be finite",
                self.space.names()[i]
            )));
        }
        let mut strong: Vec<(f32, MotionComponent)> = Vec::new();
        for (index, d) in &self.dims {
            let v = action[*index];
            let magnitude = v.abs() / d.scale;
            if magnitude >= d.threshold && v != 0.0 {
                strong.push((
                    magnitude,
                    MotionComponent {
                        dim: d.name,
                        positive: v > 0.0,
                    },
                ));
            }
        }
        // Stable sort: ties keep action-space order, so labels are deterministic.
        strong.sort_by(|a, b| b.0.total_cmp(&a.0));
        strong.truncate(self.max_components);
        Ok(LanguageMotion {
            components: strong.into_iter().map(|(_, c)| c).collect(),
        })
    }

    /// Every phrase this labeler can produce: "stop" and each ordered choice of
    /// up to `max_components` signed motion dimensions.
    pub fn all_phrases(&self) -> Vec<String> {
        fn extend(
            dims: &[DimKind],
            chosen: &mut Vec<MotionComponent>,
            left: usize,
            out: &mut std::collections::BTreeSet<String>,
        ) {
            if !chosen.is_empty() {
                out.insert(
                    LanguageMotion {
                        components: chosen.clone(),
                    }
                    .to_string(),
                );
            }
            if left == 0 {
                return;
            }
            for &dim in dims {
                if chosen.iter().any(|c| c.dim == dim) {
                    continue;
                }
                for positive in [true, false] {
                    chosen.push(MotionComponent { dim, positive });
                    extend(dims, chosen, left - 1, out);
                    chosen.pop();
                }
            }
        }
        let dims: Vec<DimKind> = self.dims.iter().map(|(_, d)| d.name).collect();
        let mut out = std::collections::BTreeSet::new();
        out.insert(STOP_PHRASE.to_string());
        extend(&dims, &mut Vec::new(), self.max_components, &mut out);
        out.into_iter().collect()
    }

    /// Parses a phrase and checks that every dimension it names exists in this space.
    pub fn parse(&self, phrase: &str) -> Result<LanguageMotion> {
        let motion = LanguageMotion::parse(phrase)?;
        if let Some(c) = motion
            .components
            .iter()
            .find(|c| self.space.index_of(c.dim).is_none())
        {
            return Err(ModelError::InvalidMotion {
                phrase: phrase.to_string(),
                reason: format!(
                    "it moves {}, which this robot's action space does not have",
                    c.dim.name()
                ),
            });
        }
        Ok(motion)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn labeler() -> MotionLabeler {
        let space = ActionSpace::mobile_manipulator();
        MotionLabeler::new(&space, &LabelerConfig::for_space(&space)).unwrap()
    }

    /// Action with the given (dimension, value) pairs and zeros elsewhere.
    fn action(values: &[(DimKind, f32)]) -> Vec<f32> {
        let space = ActionSpace::mobile_manipulator();
        let mut a = vec![0.0; space.len()];
        for &(k, v) in values {
            a[space.index_of(k).unwrap()] = v;
        }
        a
    }

    fn label(values: &[(DimKind, f32)]) -> String {
        labeler().label(&action(values)).unwrap().to_string()
    }

    #[test]
    fn paper_examples() {
        use DimKind::*;
        assert_eq!(label(&[(X, 0.04)]), "move arm forward");
        assert_eq!(label(&[(Z, 0.04), (Y, -0.02)]), "move arm up and right");
        assert_eq!(
            label(&[(X, 0.04), (Gripper, 0.5)]),
            "move arm forward and close gripper"
        );
        assert_eq!(label(&[(Yaw, -0.2)]), "rotate arm counterclockwise");
        assert_eq!(label(&[(BaseYaw, 0.2)]), "turn base left");
        assert_eq!(label(&[(Gripper, -0.9)]), "open gripper");
        assert_eq!(label(&[]), "stop");
    }

    #[test]
    fn signs_follow_the_papers_table() {
        use DimKind::*;
        assert_eq!(label(&[(Roll, 0.2)]), "rotate arm right");
        assert_eq!(label(&[(Roll, -0.2)]), "rotate arm left");
        assert_eq!(label(&[(Pitch, 0.2)]), "rotate arm up");
        assert_eq!(label(&[(Yaw, 0.2)]), "rotate arm clockwise");
        assert_eq!(label(&[(Y, 0.03)]), "move arm left");
        assert_eq!(label(&[(Z, -0.03)]), "move arm down");
        assert_eq!(label(&[(X, -0.03)]), "move arm backward");
        assert_eq!(label(&[(BaseX, 0.08)]), "move base forward");
    }

    #[test]
    fn small_actions_are_dropped_and_order_is_by_normalized_magnitude() {
        use DimKind::*;
        // x is 0.24 of its scale (kept), y 0.1 (dropped), gripper 0.9 (first).
        assert_eq!(
            label(&[(X, 0.012), (Y, 0.005), (Gripper, 0.9)]),
            "close gripper and move arm forward"
        );
        // Clauses keep directions together in magnitude order.
        assert_eq!(
            label(&[(X, 0.05), (Gripper, 0.8), (Y, 0.03)]),
            "move arm forward and left and close gripper"
        );
        assert_eq!(label(&[(Terminate, 1.0)]), "stop");
    }

    #[test]
    fn non_finite_values_are_refused_in_every_dimension() {
        use DimKind::*;
        let mut a = action(&[(X, 0.05)]);
        a[0] = f32::INFINITY;
        let err = labeler().label(&a).unwrap_err().to_string();
        assert!(err.contains("terminate is inf"), "{err}");
        let err = labeler()
            .label(&action(&[(Gripper, f32::NAN)]))
            .unwrap_err()
            .to_string();
        assert!(err.contains("gripper is NaN"), "{err}");
    }

    #[test]
    fn at_most_max_components() {
        use DimKind::*;
        let l = labeler()
            .label(&action(&[(X, 0.05), (Y, 0.045), (Z, 0.04), (Gripper, 0.5)]))
            .unwrap();
        assert_eq!(l.components.len(), 3);
        assert_eq!(l.to_string(), "move arm forward and left and up");
    }

    #[test]
    fn parse_examples() {
        use DimKind::*;
        let m = LanguageMotion::parse("Move arm forward and close gripper ").unwrap();
        assert_eq!(
            m.components,
            vec![
                MotionComponent {
                    dim: X,
                    positive: true
                },
                MotionComponent {
                    dim: Gripper,
                    positive: true
                }
            ]
        );
        let m =
            LanguageMotion::parse("move arm up and right and rotate arm counterclockwise").unwrap();
        assert_eq!(m.components.len(), 3);
        assert!(LanguageMotion::parse("stop").unwrap().is_stop());
    }

    #[test]
    fn parse_rejects_what_the_grammar_does_not_produce() {
        let cases = [
            ("", "empty"),
            ("move arm", "needs a direction"),
            ("move arm sideways", "not a direction"),
            ("move arm forward and backward", "named twice"),
            ("move arm forward and", "ends with"),
            ("dance", "expected a clause"),
            ("move arm forward and move arm left", "appears twice"),
            ("stop and move arm up", "stand alone"),
            ("move arm forward please", "unexpected word"),
            ("open gripper and close gripper", "twice"),
            ("turn base clockwise", "not a direction"),
        ];
        for (phrase, why) in cases {
            let err = LanguageMotion::parse(phrase).unwrap_err().to_string();
            assert!(err.contains(why), "{phrase:?}: {err}");
        }
    }

    #[test]
    fn labeler_parse_rejects_dimensions_outside_the_space() {
        let space = ActionSpace::tabletop();
        let l = MotionLabeler::new(&space, &LabelerConfig::for_space(&space)).unwrap();
        let err = l.parse("turn base left").unwrap_err().to_string();
        assert!(err.contains("base_yaw"), "{err}");
        assert!(l.parse("move arm left").is_ok());
    }

    #[test]
    fn labeler_config_must_cover_the_space() {
        let space = ActionSpace::tabletop();
        let mut cfg = LabelerConfig::for_space(&space);
        cfg.dims.pop();
        let err = MotionLabeler::new(&space, &cfg).unwrap_err().to_string();
        assert!(err.contains("gripper"), "{err}");
    }

    #[test]
    fn all_phrases_parse_and_include_the_labels() {
        let l = labeler();
        let phrases = l.all_phrases();
        assert!(phrases.len() > 2500, "{}", phrases.len());
        for p in &phrases {
            l.parse(p).unwrap();
        }
        let label = l
            .label(&action(&[(DimKind::X, 0.04), (DimKind::Gripper, 0.5)]))
            .unwrap();
        assert!(phrases.contains(&label.to_string()));
    }

    proptest! {
        #[test]
        fn label_then_parse_recovers_dominant_dimensions(
            a in proptest::collection::vec(-1.0f32..1.0, 10)
        ) {
            let l = labeler();
            let space = ActionSpace::mobile_manipulator();
            let scaled: Vec<f32> = a.iter().zip(&space.dims)
                .map(|(v, d)| v * (d.high - d.low) / 2.0).collect();
            let motion = l.label(&scaled).unwrap();
            let parsed = l.parse(&motion.to_string()).unwrap();
            prop_assert_eq!(parsed.component_set(), motion.component_set());
            // Every parsed component is really above threshold with that sign,
            // and nothing stronger was left out.
            let cfg = LabelerConfig::for_space(&space);
            let weakest = motion.components.iter().map(|c| {
                let i = space.index_of(c.dim).unwrap();
                let d = cfg.dims.iter().find(|d| d.name == c.dim).unwrap();
                prop_assert_eq!(scaled[i] > 0.0, c.positive);
                prop_assert!(scaled[i].abs() / d.scale >= d.threshold);
                Ok(scaled[i].abs() / d.scale)
            }).collect::<std::result::Result<Vec<f32>, _>>()?;
            if motion.components.len() == 3 {
                let min = weakest.iter().cloned().fold(f32::INFINITY, f32::min);
                for d in &cfg.dims {
                    let i = space.index_of(d.name).unwrap();
                    if !motion.components.iter().any(|c| c.dim == d.name) {
                        prop_assert!(scaled[i].abs() / d.scale <= min);
                    }
                }
            }
        }
    }
}
