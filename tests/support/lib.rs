//! Helpers shared by the end-to-end tests in `tests/`.

/// Runs the `maxv1` command line in-process with these arguments (without the program name).
pub fn maxv1(args: &[&str]) -> anyhow::Result<()> {
    let mut full = vec!["maxv1"];
    full.extend_from_slice(args);
    maxv1_cli::run_from(full)
}

/// `maxv1 synth` into `dir/w` (scenes, samples per scene, image size `WxH`, lidar azimuth steps),
/// then `maxv1 prepare` of every scene into `dir/all.jsonl`; returns (dataroot, index).
pub fn synth_and_index(
    dir: &std::path::Path,
    scenes: usize,
    samples: usize,
    image_size: &str,
    azimuth_steps: usize,
) -> anyhow::Result<(std::path::PathBuf, std::path::PathBuf)> {
    let root = dir.join("w");
    let index = dir.join("all.jsonl");
    let (root_s, index_s) = (root.to_string_lossy().into_owned(), index.to_string_lossy().into_owned());
    let (sc, sa, az) = (scenes.to_string(), samples.to_string(), azimuth_steps.to_string());
    maxv1(&[
        "synth",
        "--out",
        &root_s,
        "--scenes",
        &sc,
        "--samples-per-scene",
        &sa,
        "--image-size",
        image_size,
        "--lidar-azimuth-steps",
        &az,
    ])?;
    maxv1(&["prepare", "--dataroot", &root_s, "--version", "v1.0-synth", "--out", &index_s])?;
    Ok((root, index))
}
