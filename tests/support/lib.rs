//! Helpers shared by the end-to-end tests in `tests/`.

/// Runs the `maxv1` command line in-process with these arguments (without the program name).
pub fn maxv1(args: &[&str]) -> anyhow::Result<()> {
    let mut full = vec!["maxv1"];
    full.extend_from_slice(args);
    maxv1_cli::run_from(full)
}

/// A synthetic world in `dir/w` (scenes, samples per scene, image size `WxH`, lidar azimuth
/// steps; seed 0), every scene indexed into `dir/all.jsonl`, as `maxv1 synth` then
/// `maxv1 prepare` write them (tests/cli.rs runs those two commands themselves); returns
/// (dataroot, index).
pub fn synth_and_index(
    dir: &std::path::Path,
    scenes: usize,
    samples: usize,
    image_size: &str,
    azimuth_steps: usize,
) -> anyhow::Result<(std::path::PathBuf, std::path::PathBuf)> {
    let (root, index) = (dir.join("w"), dir.join("all.jsonl"));
    let (w, h) = image_size.split_once('x').ok_or_else(|| anyhow::anyhow!("image size {image_size}: expected WxH"))?;
    let cfg = maxv1_data::synth::SynthConfig {
        scenes,
        samples_per_scene: samples,
        width: w.parse()?,
        height: h.parse()?,
        lidar_azimuth_steps: azimuth_steps,
        ..Default::default()
    };
    maxv1_data::synth::generate_indexed(&root, &cfg, &index)?;
    Ok((root, index))
}
