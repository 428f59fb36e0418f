//! `maxv1 metrics` and `maxv1 plot-l2`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use maxv1_data::index::read_index;
use maxv1_eval::collision::load_future_agents;
use maxv1_eval::l2::Protocol;
use maxv1_eval::plot::plot_per_step;
use maxv1_eval::predictions::read_predictions;
use maxv1_eval::report::{Report, ReportOptions, build_report};

/// Masking protocols.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum ProtocolArg {
    /// Each step averaged over the samples where it is valid.
    Valid,
    /// UniAD / shared-evaluator quirk: masked error divided by all samples.
    Uniad,
}

impl From<ProtocolArg> for Protocol {
    fn from(p: ProtocolArg) -> Protocol {
        match p {
            ProtocolArg::Valid => Protocol::Valid,
            ProtocolArg::Uniad => Protocol::Uniad,
        }
    }
}

/// Arguments of `maxv1 metrics`.
#[derive(Debug, Args)]
pub struct MetricsArgs {
    /// Predictions (JSON Lines: sample_token, waypoints; "failed": true for unparsable text).
    #[arg(long)]
    pub pred: PathBuf,
    /// Ground truth: an index written by `maxv1 prepare`.
    #[arg(long)]
    pub gt: PathBuf,
    /// Masking protocol of the per-step means.
    #[arg(long, value_enum, default_value = "valid")]
    pub protocol: ProtocolArg,
    /// Horizon (s) of the lambda* fit.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u8).range(1..=5))]
    pub horizon: u8,
    /// Also print the L2 of lambda* x prediction (always in the JSON report).
    #[arg(long)]
    pub rescale: bool,
    /// Evaluate the intersection when predictions and ground truth do not match one-to-one.
    #[arg(long)]
    pub allow_missing: bool,
    /// Dataroot with the annotation tables: enables the collision rate.
    #[arg(long)]
    pub dataroot: Option<PathBuf>,
    /// Version folder under the dataroot (found automatically when there is only one).
    #[arg(long)]
    pub version: Option<String>,
    /// Write the JSON report here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Name of the method in the printed table.
    #[arg(long, default_value = "model")]
    pub name: String,
}

/// Writes a report as pretty JSON.
pub fn write_report(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    maxv1_data::durable::write(path, (serde_json::to_string_pretty(value)? + "\n").as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// Runs `maxv1 metrics`.
pub fn run(a: MetricsArgs) -> Result<()> {
    let gt = read_index(&a.gt)?;
    let preds = read_predictions(&a.pred)?;
    let agents = a.dataroot.as_deref().map(|d| load_future_agents(d, a.version.as_deref())).transpose()?;
    let opts =
        ReportOptions { protocol: a.protocol.into(), horizon_s: a.horizon as usize, allow_missing: a.allow_missing };
    let report = build_report(&gt, &preds, agents.as_ref(), &opts)?;
    println!("{}", report.markdown(&a.name, a.rescale));
    if a.rescale {
        println!("\n{}\n{}", report.zero_shot_markdown(&a.name), report.lambda_summary());
    }
    if let Some(out) = &a.out {
        write_report(out, &report)?;
        println!("report: {}", out.display());
    }
    Ok(())
}

/// Arguments of `maxv1 plot-l2`.
#[derive(Debug, Args)]
pub struct PlotArgs {
    /// Reports written by `maxv1 metrics --out` (repeat for several; labelled by file stem).
    #[arg(long = "report", required = true)]
    pub reports: Vec<PathBuf>,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs `maxv1 plot-l2`.
pub fn plot(a: PlotArgs) -> Result<()> {
    let mut series = Vec::new();
    for p in &a.reports {
        let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        let r: Report =
            serde_json::from_str(&text).with_context(|| format!("{} is not a maxv1 metrics report", p.display()))?;
        let name = p.file_stem().map_or_else(|| p.display().to_string(), |s| s.to_string_lossy().into_owned());
        series.push((name, r.per_step));
    }
    let img = plot_per_step(&series, "L2 (m) per step vs horizon");
    img.save(&a.out).with_context(|| format!("writing {}", a.out.display()))?;
    println!("plot: {}", a.out.display());
    Ok(())
}
