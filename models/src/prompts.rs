//! The two query prompts of RT-H (paper, appendix A) and the flat RT-2 prompt.

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// Prompt templates with `{task}` and `{motion}` placeholders.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PromptTemplates {
    /// Language-motion query (π_h).
    pub motion: String,
    /// Action query conditioned on a motion (π_l).
    pub action: String,
    /// Flat action query without a motion (RT-2).
    pub flat: String,
}

impl Default for PromptTemplates {
    fn default() -> Self {
        Self {
            motion: "Q: What skill should the robot do to {task}? A: ".into(),
            action:
                "Q: What action should the robot do to {task}, with current skill: {motion}? A: "
                    .into(),
            flat: "Q: What action should the robot do to {task}? A: ".into(),
        }
    }
}

impl PromptTemplates {
    pub fn validate(&self) -> Result<()> {
        let need = |field: &str, t: &str, ph: &str, want: bool| {
            if t.contains(ph) != want {
                let verb = if want {
                    "must contain"
                } else {
                    "must not contain"
                };
                return Err(ModelError::InvalidConfig(format!(
                    "prompts.{field} {verb} {ph}"
                )));
            }
            Ok(())
        };
        need("motion", &self.motion, "{task}", true)?;
        need("motion", &self.motion, "{motion}", false)?;
        need("action", &self.action, "{task}", true)?;
        need("action", &self.action, "{motion}", true)?;
        need("flat", &self.flat, "{task}", true)?;
        need("flat", &self.flat, "{motion}", false)
    }

    pub fn motion_prompt(&self, task: &str) -> String {
        self.motion.replace("{task}", task)
    }

    pub fn action_prompt(&self, task: &str, motion: &str) -> String {
        // Substitute the motion first so a task containing "{motion}" stays literal.
        self.action
            .replace("{motion}", motion)
            .replacen("{task}", task, 1)
    }

    pub fn flat_prompt(&self, task: &str) -> String {
        self.flat.replace("{task}", task)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prompts_match_the_paper() {
        let p = PromptTemplates::default();
        assert_eq!(
            p.motion_prompt("pick the red cube"),
            "Q: What skill should the robot do to pick the red cube? A: "
        );
        assert_eq!(
            p.action_prompt("pick the red cube", "move arm forward"),
            "Q: What action should the robot do to pick the red cube, with current skill: move arm forward? A: "
        );
        p.validate().unwrap();
    }

    #[test]
    fn templates_without_placeholders_are_rejected() {
        let p = PromptTemplates {
            action: "Q: {task}?".into(),
            ..Default::default()
        };
        assert!(p
            .validate()
            .unwrap_err()
            .to_string()
            .contains("prompts.action"));
    }
}
