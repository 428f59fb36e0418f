//! The datasets maxv1 indexes, and the one dispatch from a dataset folder to its index: nuScenes
//! (and anything in its format, the synthetic world included) for training and evaluation,
//! View-of-Delft and Oxford RobotCar for the zero-shot tables.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::index::{IndexOptions, IndexRecord, build_index, write_index};
use crate::nuscenes::{LoadOptions, NuScenes};
use crate::robotcar::{RobotCarOptions, robotcar_index};
use crate::vod::{VodOptions, vod_index};

/// A dataset format, as an index record names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Dataset {
    /// nuScenes v1.0 (and anything in its format, e.g. the synthetic world).
    Nuscenes,
    /// View-of-Delft, KITTI-style release (`lidar/{training,testing}/...`).
    Vod,
    /// One Oxford RobotCar traversal folder (`gps/ins.csv`, `stereo.timestamps`, `stereo/centre/`).
    Robotcar,
}

impl Dataset {
    /// Every dataset, in the order the help lists them.
    pub const ALL: [Dataset; 3] = [Dataset::Nuscenes, Dataset::Vod, Dataset::Robotcar];

    /// The name in index records and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Dataset::Nuscenes => "nuscenes",
            Dataset::Vod => "vod",
            Dataset::Robotcar => "robotcar",
        }
    }
}

impl Dataset {
    /// The dataset's own spelling, for messages.
    pub fn title(self) -> &'static str {
        match self {
            Dataset::Nuscenes => "nuScenes",
            Dataset::Vod => "View-of-Delft",
            Dataset::Robotcar => "RobotCar",
        }
    }
}

impl std::fmt::Display for Dataset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Dataset {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        Dataset::ALL
            .into_iter()
            .find(|d| d.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| format!("unknown dataset '{s}' (expected {})", Dataset::ALL.map(Dataset::name).join(", ")))
    }
}

/// What to index, with the options of its dataset.
#[derive(Debug, Clone)]
pub enum IndexSource {
    /// A nuScenes version folder of the dataroot.
    NuScenes {
        /// The version folder, e.g. `v1.0-trainval`.
        version: String,
        /// Split, frame, thresholds, instructions.
        options: IndexOptions,
    },
    /// A View-of-Delft release.
    Vod(VodOptions),
    /// One RobotCar traversal.
    RobotCar(RobotCarOptions),
}

impl IndexSource {
    /// The dataset this source reads.
    pub fn dataset(&self) -> Dataset {
        match self {
            IndexSource::NuScenes { .. } => Dataset::Nuscenes,
            IndexSource::Vod(_) => Dataset::Vod,
            IndexSource::RobotCar(_) => Dataset::Robotcar,
        }
    }
}

/// Indexes `dataroot` and writes the index to `out` (its folder created); returns the records.
/// `progress(done, total)` follows the nuScenes scenes (the zero-shot sets are indexed in one go).
pub fn prepare_index(
    dataroot: &Path,
    source: &IndexSource,
    out: &Path,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Vec<IndexRecord>> {
    source_check(source)?;
    let records = match source {
        IndexSource::Vod(o) => vod_index(dataroot, o)?,
        IndexSource::RobotCar(o) => robotcar_index(dataroot, o)?,
        IndexSource::NuScenes { version, options } => {
            let db = NuScenes::load(dataroot, version, LoadOptions { annotations: false })?;
            let total = db.scene.rows().iter().filter(|s| options.split.contains(&s.name)).count();
            build_index(&db, options, &|n| progress(n, total))?
        }
    };
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
    }
    write_index(out, &records)?;
    Ok(records)
}

/// The category thresholds of a source are usable: the step one of the ten waypoints, the yaw
/// threshold inside (0, 180) degrees.
fn source_check(source: &IndexSource) -> Result<()> {
    let t = match source {
        IndexSource::NuScenes { options, .. } => &options.thresholds,
        IndexSource::Vod(o) => &o.thresholds,
        IndexSource::RobotCar(o) => &o.thresholds,
    };
    t.check()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_through_text_and_json() {
        for d in Dataset::ALL {
            assert_eq!(d.name().parse::<Dataset>().unwrap(), d);
            assert_eq!(serde_json::to_string(&d).unwrap(), format!("\"{}\"", d.name()));
        }
        assert_eq!("VoD".parse::<Dataset>().unwrap(), Dataset::Vod);
        let e = "kitti".parse::<Dataset>().unwrap_err();
        assert!(e.contains("'kitti'") && e.contains("nuscenes, vod, robotcar"), "{e}");
        assert!(serde_json::from_str::<Dataset>("\"kitti\"").is_err());
    }
}
