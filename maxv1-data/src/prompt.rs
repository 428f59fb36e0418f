//! The Max-V1 prompt (paper appendix "Question Design").
//!
//! The scene description is the nuScenes scene `description` (the test split has none and gets
//! the paper's placeholder); the instruction comes from doScenes at training time and is empty at
//! evaluation. Substitution is literal, as in the paper: an empty instruction gives "You want .".

/// The placeholder the paper uses for the test split.
pub const TEST_PLACEHOLDER: &str = "## No descriptions available for the test set. ##";

const RULES: &str = "You are a responsible driver, you need to follow the rules of the road and stay safe as efficiently as possible. Every 0.5s, the coordinates are represented by [x, y], where x is the front and y is the left and right direction, and the trajectory of the future 5s is output in the format [x1, y1], [x2, y2],..., [x10, y10]].";

/// Builds prompts; one builder per run so the ablation switch is set in one place.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PromptBuilder {
    /// Include the scene-description sentence (off for the paper's description ablation, which
    /// drops the whole first sentence).
    pub use_description: bool,
}

impl Default for PromptBuilder {
    fn default() -> Self {
        PromptBuilder { use_description: true }
    }
}

impl PromptBuilder {
    /// The prompt text. `description` is `None` on the test split (the placeholder is used).
    pub fn build(&self, description: Option<&str>, instruction: &str) -> String {
        let mut s = String::with_capacity(512);
        if self.use_description {
            s.push_str("You are given a description of the current scene: ");
            s.push_str(description.unwrap_or(TEST_PLACEHOLDER));
            s.push_str(". ");
        }
        s.push_str("You want ");
        s.push_str(instruction);
        s.push_str(". ");
        s.push_str(RULES);
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_text() {
        let p = PromptBuilder::default().build(Some("Night, rain, turn left"), "follow the road");
        assert_eq!(
            p,
            "You are given a description of the current scene: Night, rain, turn left. You want follow the road. You are a responsible driver, you need to follow the rules of the road and stay safe as efficiently as possible. Every 0.5s, the coordinates are represented by [x, y], where x is the front and y is the left and right direction, and the trajectory of the future 5s is output in the format [x1, y1], [x2, y2],..., [x10, y10]]."
        );
    }

    #[test]
    fn test_split_and_ablation() {
        let p = PromptBuilder::default().build(None, "");
        assert!(p.starts_with("You are given a description of the current scene: ## No descriptions available for the test set. ##. You want . You are"));
        let p = PromptBuilder { use_description: false }.build(Some("ignored"), "");
        assert!(p.starts_with("You want . You are a responsible driver"));
        assert!(!p.contains("ignored"));
    }
}
