//! Headerless little-endian f32 point clouds: nuScenes LIDAR_TOP `.pcd.bin` (x, y, z,
//! intensity, ring) and KITTI / View-of-Delft `.bin` (x, y, z, reflectance).

use std::io::Write;
use std::path::Path;

use crate::error::{DataError, Result};

/// The record layout of a point-cloud file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PointLayout {
    /// nuScenes LIDAR_TOP: 5 x f32 (x, y, z, intensity 0-255, ring 0-31).
    NuScenes,
    /// KITTI / VoD velodyne: 4 x f32 (x, y, z, reflectance).
    Kitti,
}

impl PointLayout {
    /// f32 fields per point.
    pub fn fields(self) -> usize {
        match self {
            PointLayout::NuScenes => 5,
            PointLayout::Kitti => 4,
        }
    }
}

/// A point cloud: `fields` f32 per point, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct PointCloud {
    /// The layout the data was read with.
    pub layout: PointLayout,
    /// `n_points * layout.fields()` values.
    pub data: Vec<f32>,
}

impl PointCloud {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.data.len() / self.layout.fields()
    }

    /// Whether there are no points.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Point `i` as its fields.
    pub fn point(&self, i: usize) -> &[f32] {
        let f = self.layout.fields();
        &self.data[i * f..(i + 1) * f]
    }
}

/// Anything that holds points as f32 fields: an owned [`PointCloud`] or a [`MappedPoints`] file.
pub trait Points {
    /// The record layout.
    fn layout(&self) -> PointLayout;
    /// `n_points * layout().fields()` values.
    fn values(&self) -> &[f32];
}

impl Points for PointCloud {
    fn layout(&self) -> PointLayout {
        self.layout
    }
    fn values(&self) -> &[f32] {
        &self.data
    }
}

/// A point-cloud file memory-mapped and viewed in place as f32 (no copy; little-endian hosts).
#[derive(Debug)]
pub struct MappedPoints {
    layout: PointLayout,
    map: memmap2::Mmap,
}

impl Points for MappedPoints {
    fn layout(&self) -> PointLayout {
        self.layout
    }
    fn values(&self) -> &[f32] {
        // The mapping is page-aligned and its length was checked to be whole points.
        bytemuck::cast_slice(&self.map[..])
    }
}

/// Memory-maps a point-cloud file (the fastest way to project a sweep once). On big-endian hosts
/// use [`read_points`], which converts.
pub fn map_points(path: &Path, layout: PointLayout) -> Result<MappedPoints> {
    if cfg!(target_endian = "big") {
        return Err(DataError::Unsupported("memory-mapped point clouds need a little-endian host; use read_points"));
    }
    let f = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let len = f.metadata().map_err(|e| DataError::io(path, e))?.len();
    check_bytes(path, len, layout)?;
    if len == 0 {
        // An empty file cannot be mapped; an empty anonymous map stands in for it.
        let map = memmap2::MmapMut::map_anon(0).and_then(|m| m.make_read_only()).map_err(|e| DataError::io(path, e))?;
        return Ok(MappedPoints { layout, map });
    }
    // SAFETY: read-only mapping of a dataset file; another process truncating it while we read
    // is outside what we can defend against (as for every memory-mapped reader).
    let map = unsafe { memmap2::Mmap::map(&f) }.map_err(|e| DataError::io(path, e))?;
    Ok(MappedPoints { layout, map })
}

/// Checks that a file's length is a whole number of points without reading it.
pub fn check_len(path: &Path, layout: PointLayout) -> Result<u64> {
    let len = std::fs::metadata(path).map_err(|e| DataError::io(path, e))?.len();
    check_bytes(path, len, layout)?;
    Ok(len / (4 * layout.fields()) as u64)
}

/// Reads a whole point-cloud file in one go, straight into the f32 buffer (no second copy).
pub fn read_points(path: &Path, layout: PointLayout) -> Result<PointCloud> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let len = f.metadata().map_err(|e| DataError::io(path, e))?.len();
    check_bytes(path, len, layout)?;
    let mut data = vec![0f32; (len / 4) as usize];
    f.read_exact(bytemuck::cast_slice_mut(&mut data)).map_err(|e| DataError::io(path, e))?;
    // The files are little-endian; on a big-endian machine swap in place.
    if cfg!(target_endian = "big") {
        for v in &mut data {
            *v = f32::from_bits(v.to_bits().swap_bytes());
        }
    }
    Ok(PointCloud { layout, data })
}

/// Parses point-cloud bytes already in memory (a memory map, a network buffer); `path` only names
/// the source in errors.
pub fn parse_points(bytes: &[u8], layout: PointLayout, path: &Path) -> Result<PointCloud> {
    check_bytes(path, bytes.len() as u64, layout)?;
    let data = bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    Ok(PointCloud { layout, data })
}

fn check_bytes(path: &Path, len: u64, layout: PointLayout) -> Result<()> {
    let record = 4 * layout.fields();
    if !len.is_multiple_of(record as u64) {
        return Err(DataError::BadPointCloud { path: path.to_path_buf(), len, record, fields: layout.fields() });
    }
    Ok(())
}

/// Writes points as little-endian f32 (used by the synthetic world).
pub fn write_points(path: &Path, data: &[f32]) -> Result<()> {
    let mut buf = Vec::with_capacity(data.len() * 4);
    for v in data {
        buf.extend_from_slice(&v.to_le_bytes());
    }
    let mut f = std::fs::File::create(path).map_err(|e| DataError::io(path, e))?;
    f.write_all(&buf).map_err(|e| DataError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_corrupt_length() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.pcd.bin");
        let pts = [1.0f32, 2.0, 3.0, 100.0, 7.0, -1.0, -2.0, -3.0, 5.0, 31.0];
        write_points(&p, &pts).unwrap();
        let pc = read_points(&p, PointLayout::NuScenes).unwrap();
        assert_eq!(pc.len(), 2);
        assert_eq!(pc.point(1), &[-1.0, -2.0, -3.0, 5.0, 31.0]);
        // 40 bytes are 2 nuScenes points but 2.5 KITTI points.
        let e = read_points(&p, PointLayout::Kitti).unwrap_err().to_string();
        assert!(e.contains("40 bytes") && e.contains("a.pcd.bin") && e.contains("16"), "{e}");
        let mapped = map_points(&p, PointLayout::NuScenes).unwrap();
        assert_eq!(mapped.values(), &pc.data[..]);
        assert!(map_points(&p, PointLayout::Kitti).is_err());
        let parsed = parse_points(&std::fs::read(&p).unwrap(), PointLayout::NuScenes, &p).unwrap();
        assert_eq!(parsed, pc);
        assert!(parse_points(&[0u8; 7], PointLayout::Kitti, Path::new("mem")).unwrap_err().to_string().contains("mem"));
        std::fs::write(&p, [0u8; 21]).unwrap();
        let e = read_points(&p, PointLayout::NuScenes).unwrap_err().to_string();
        assert!(e.contains("21 bytes is not a multiple of 20"), "{e}");
    }
}
