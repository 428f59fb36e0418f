//! The official nuScenes splits by scene name, shipped as data.
//!
//! The lists in `data/splits/` are exported from nuscenes-devkit 1.2.0
//! (`nuscenes/utils/splits.py`) by `tools/export_splits.py`. A partial or synthetic dataset is
//! filtered by scene name, so a split selects whichever of its scenes are present.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// A named split.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    /// 700 scenes.
    Train,
    /// 150 scenes.
    Val,
    /// 150 scenes (no annotations, no descriptions for Max-V1).
    Test,
    /// 8 scenes of v1.0-mini.
    MiniTrain,
    /// 2 scenes of v1.0-mini.
    MiniVal,
    /// First half of train.
    TrainDetect,
    /// Second half of train.
    TrainTrack,
    /// Every scene of the loaded version.
    All,
}

impl Split {
    /// Every split name accepted on the command line.
    pub const NAMES: [&'static str; 8] =
        ["train", "val", "test", "mini_train", "mini_val", "train_detect", "train_track", "all"];

    /// The split's scene names; `None` for [`Split::All`].
    pub fn scene_names(self) -> Option<impl Iterator<Item = &'static str>> {
        let text = match self {
            Split::Train => include_str!("../data/splits/train.txt"),
            Split::Val => include_str!("../data/splits/val.txt"),
            Split::Test => include_str!("../data/splits/test.txt"),
            Split::MiniTrain => include_str!("../data/splits/mini_train.txt"),
            Split::MiniVal => include_str!("../data/splits/mini_val.txt"),
            Split::TrainDetect => include_str!("../data/splits/train_detect.txt"),
            Split::TrainTrack => include_str!("../data/splits/train_track.txt"),
            Split::All => return None,
        };
        Some(text.lines().filter(|l| !l.is_empty()))
    }

    /// Whether a scene name belongs to this split.
    pub fn contains(self, scene_name: &str) -> bool {
        self.scene_names().is_none_or(|mut names| names.any(|n| n == scene_name))
    }

    /// Name as on the command line.
    pub fn name(self) -> &'static str {
        Split::NAMES[self as usize]
    }
}

impl fmt::Display for Split {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Split {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        const ALL: [Split; 8] = [
            Split::Train,
            Split::Val,
            Split::Test,
            Split::MiniTrain,
            Split::MiniVal,
            Split::TrainDetect,
            Split::TrainTrack,
            Split::All,
        ];
        ALL.into_iter()
            .find(|sp| sp.name() == s)
            .ok_or_else(|| format!("unknown split '{s}' (expected one of {})", Split::NAMES.join(", ")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn official_sizes() {
        let n = |s: Split| s.scene_names().unwrap().count();
        assert_eq!(n(Split::Train), 700);
        assert_eq!(n(Split::Val), 150);
        assert_eq!(n(Split::Test), 150);
        assert_eq!(n(Split::MiniTrain), 8);
        assert_eq!(n(Split::MiniVal), 2);
        assert_eq!(n(Split::TrainDetect) + n(Split::TrainTrack), 700);
        assert!(Split::MiniVal.contains("scene-0103") && Split::MiniVal.contains("scene-0916"));
        assert!(Split::Val.contains("scene-0003") && !Split::Train.contains("scene-0003"));
        assert!(Split::All.contains("anything"));
    }

    #[test]
    fn train_val_test_are_disjoint() {
        let mut all: Vec<&str> =
            [Split::Train, Split::Val, Split::Test].into_iter().flat_map(|s| s.scene_names().unwrap()).collect();
        all.sort();
        all.dedup();
        assert_eq!(all.len(), 1000);
    }

    #[test]
    fn parse_names() {
        for n in Split::NAMES {
            assert_eq!(n.parse::<Split>().unwrap().name(), n);
        }
        assert!("validation".parse::<Split>().unwrap_err().contains("mini_val"));
    }
}
