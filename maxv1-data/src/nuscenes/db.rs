//! Loading a version folder into typed tables with O(1) token look-up.
//!
//! Each table file is memory-mapped and parsed straight into typed records
//! (`serde_json::from_slice`), so no `serde_json::Value` tree is built and the text is never held
//! twice: the 1.3 GB `sample_data.json` of v1.0-trainval costs its mapping plus its records.
//! Tables are parsed in parallel (rayon) and the mapping is dropped as soon as a table is parsed.

use std::path::{Path, PathBuf};

use rustc_hash::FxHashMap;

use super::tables::*;
use crate::error::{DataError, Result};
use crate::token::Token;

/// One table: its rows in file order and an index from token to row.
#[derive(Debug)]
pub struct Table<T> {
    rows: Vec<T>,
    by_token: FxHashMap<Token, u32>,
}

impl<T: Record> Table<T> {
    /// Builds the token index over `rows`; a duplicate token is an error.
    pub fn new(rows: Vec<T>) -> Result<Self> {
        let mut by_token = FxHashMap::with_capacity_and_hasher(rows.len(), Default::default());
        for (i, r) in rows.iter().enumerate() {
            if by_token.insert(r.token().clone(), i as u32).is_some() {
                return Err(DataError::InvalidRecord {
                    table: T::TABLE,
                    token: r.token().to_string(),
                    field: "token",
                    reason: "duplicate token".into(),
                });
            }
        }
        Ok(Table { rows, by_token })
    }

    /// Rows in file order.
    pub fn rows(&self) -> &[T] {
        &self.rows
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// Whether the table has no rows.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Row index of a token, if present.
    pub fn index_of(&self, token: &Token) -> Option<usize> {
        self.by_token.get(token).map(|&i| i as usize)
    }

    /// The record of `token`; `from` names the referring record and field for the error.
    pub fn get(&self, token: &Token, from: impl FnOnce() -> String) -> Result<&T> {
        self.index_of(token).map(|i| &self.rows[i]).ok_or_else(|| DataError::DanglingToken {
            table: T::TABLE,
            token: token.to_string(),
            from: from(),
        })
    }
}

/// Which tables to read. The annotation tables (`sample_annotation`, `instance`) are the largest
/// after `sample_data` and are not needed to build the waypoint index.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoadOptions {
    /// Read `sample_annotation` and `instance` (otherwise they are empty tables).
    pub annotations: bool,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions { annotations: true }
    }
}

/// A loaded nuScenes version: all 13 tables.
#[derive(Debug)]
pub struct NuScenes {
    /// The dataroot (parent of the version folder, `samples/`, `maps/`).
    pub dataroot: PathBuf,
    /// Version folder name, e.g. `v1.0-mini`.
    pub version: String,
    /// The `scene` table.
    pub scene: Table<Scene>,
    /// The `sample` table.
    pub sample: Table<Sample>,
    /// The `sample_data` table.
    pub sample_data: Table<SampleData>,
    /// The `ego_pose` table.
    pub ego_pose: Table<EgoPose>,
    /// The `calibrated_sensor` table.
    pub calibrated_sensor: Table<CalibratedSensor>,
    /// The `sensor` table.
    pub sensor: Table<Sensor>,
    /// The `log` table.
    pub log: Table<Log>,
    /// The `map` table.
    pub map: Table<Map>,
    /// The `sample_annotation` table.
    pub sample_annotation: Table<SampleAnnotation>,
    /// The `instance` table.
    pub instance: Table<Instance>,
    /// The `category` table.
    pub category: Table<Category>,
    /// The `attribute` table.
    pub attribute: Table<Attribute>,
    /// The `visibility` table.
    pub visibility: Table<Visibility>,
}

/// Parses one table file of `dir` into typed records.
pub fn read_table<T: Record>(dir: &Path) -> Result<Vec<T>> {
    let path = dir.join(format!("{}.json", T::TABLE));
    let file = std::fs::File::open(&path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => DataError::MissingTable { table: T::TABLE, path: path.clone() },
        _ => DataError::io(&path, e),
    })?;
    let len = file.metadata().map_err(|e| DataError::io(&path, e))?.len();
    if len == 0 {
        return Err(DataError::MalformedJson {
            path,
            line: 1,
            column: 0,
            message: "empty file (a table is a JSON array, `[]` when empty)".into(),
        });
    }
    if len <= MAP_TABLES_ABOVE {
        let bytes = std::fs::read(&path).map_err(|e| DataError::io(&path, e))?;
        return serde_json::from_slice(&bytes).map_err(|e| DataError::json(&path, &e));
    }
    // SAFETY: the mapping is read-only and lives only for this parse. A file truncated by another
    // process while it is mapped ends the process with SIGBUS (the limit of every memory-mapped
    // reader); only tables too large to copy cheaply take that risk (docs/data.md).
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| DataError::io(&path, e))?;
    #[cfg(unix)]
    let _ = map.advise(memmap2::Advice::Sequential);
    serde_json::from_slice(&map).map_err(|e| DataError::json(&path, &e))
}

/// Tables up to this size are read into memory; larger ones (v1.0-trainval's 1.3 GB
/// `sample_data.json`) are memory-mapped, so they need no second buffer of their size.
pub const MAP_TABLES_ABOVE: u64 = 64 << 20;

fn table<T: Record>(dir: &Path, read: bool) -> Result<Table<T>> {
    if read { Table::new(read_table(dir)?) } else { Table::new(Vec::new()) }
}

impl NuScenes {
    /// Loads `dataroot/version/*.json`.
    pub fn load(dataroot: impl AsRef<Path>, version: &str, opts: LoadOptions) -> Result<Self> {
        let dataroot = dataroot.as_ref().to_path_buf();
        let dir = dataroot.join(version);
        if !dir.is_dir() {
            return Err(DataError::MissingTable { table: "scene", path: dir.join("scene.json") });
        }
        let _span = tracing::info_span!("loading nuScenes tables", version, dataroot = %dataroot.display()).entered();
        let t0 = std::time::Instant::now();
        let d = dir.as_path();
        let ann = opts.annotations;
        // The two big tables go to their own threads; the small ones share a third.
        let ((sample_data, ego_pose), (rest, (sample_annotation, instance))) = rayon::join(
            || rayon::join(|| table(d, true), || table(d, true)),
            || {
                rayon::join(
                    || {
                        Ok::<_, DataError>((
                            table(d, true)?,
                            table(d, true)?,
                            table(d, true)?,
                            table(d, true)?,
                            table(d, true)?,
                            table(d, true)?,
                            table(d, true)?,
                            table(d, true)?,
                            table(d, true)?,
                        ))
                    },
                    || rayon::join(|| table(d, ann), || table(d, ann)),
                )
            },
        );
        let (scene, sample, calibrated_sensor, sensor, log, map, category, attribute, visibility) = rest?;
        tracing::info!(
            scenes = scene.len(),
            samples = sample.len(),
            "tables loaded in {:.1} s",
            t0.elapsed().as_secs_f64()
        );
        Ok(NuScenes {
            dataroot,
            version: version.to_string(),
            scene,
            sample,
            sample_data: sample_data?,
            ego_pose: ego_pose?,
            calibrated_sensor,
            sensor,
            log,
            map,
            sample_annotation: sample_annotation?,
            instance: instance?,
            category,
            attribute,
            visibility,
        })
    }

    /// The channel name of a sample_data record, through calibrated_sensor -> sensor.
    pub fn channel_of(&self, sd: &SampleData) -> Result<&str> {
        let cs = self
            .calibrated_sensor
            .get(&sd.calibrated_sensor_token, || format!("sample_data '{}'.calibrated_sensor_token", sd.token))?;
        let sensor = self.sensor.get(&cs.sensor_token, || format!("calibrated_sensor '{}'.sensor_token", cs.token))?;
        Ok(&sensor.channel)
    }
}

/// The version folder of a dataroot: `version` when given, else the only sub-folder holding a
/// `scene.json` (an error names the dataroot when there is none or several).
pub fn resolve_version(dataroot: &Path, version: Option<&str>) -> Result<String> {
    if let Some(v) = version {
        return Ok(v.to_string());
    }
    let found: Vec<String> = std::fs::read_dir(dataroot)
        .map_err(|e| DataError::io(dataroot, e))?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().join("scene.json").is_file())
        .filter_map(|e| e.file_name().into_string().ok())
        .collect();
    match found.as_slice() {
        [one] => Ok(one.clone()),
        _ => Err(DataError::NoSingleVersion { dataroot: dataroot.to_path_buf(), found }),
    }
}
