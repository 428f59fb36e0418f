//! # maxv1-cli
//!
//! The thin command line of maxv1: `main` -> [`run_from`] -> one function per subcommand. Raw
//! clap arguments are validated into the library crates' own option types; all work is done
//! there.

use std::ffi::OsString;

use anyhow::{Context, Result};
use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};

mod demo;
mod hints;
mod inspect;
mod metrics;
mod placement;
mod predict;
mod prepare;
mod progress;
mod project_lidar;
mod synth;
mod train;
mod viz;

/// Max-V1: end-to-end driving as next-waypoint prediction with a vision-language model.
#[derive(Debug, Parser)]
#[command(
    name = "maxv1",
    version,
    about = "Max-V1: end-to-end driving as next waypoint prediction with a vision-language model",
    long_about = None
)]
pub struct Cli {
    /// Log filter: a level (error, warn, info, debug, trace) or RUST_LOG syntax
    /// (`maxv1_train=info,warn`). Without it, the RUST_LOG environment variable, else `warn`.
    #[arg(long, global = true)]
    pub log: Option<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the main job on the embedded synthetic world: generate it, index it, train a tiny
    /// model, evaluate it against the baselines on held-out scenes.
    Demo(demo::DemoArgs),
    /// Fine-tune a model (Max-V1 regression or the text baseline) on an index; resumable.
    Train(Box<train::TrainArgs>),
    /// Predict trajectories of an index with a trained model (JSON Lines for `maxv1 metrics`).
    Predict(predict::PredictArgs),
    /// Predict and score in one go: the paper-style table, report.json, optional pictures.
    Eval(predict::EvalArgs),
    /// Generate the synthetic driving world in the nuScenes on-disk format.
    Synth(synth::SynthArgs),
    /// Build the sample index (one JSON line per keyframe sample with ground-truth waypoints).
    Prepare(prepare::PrepareArgs),
    /// L2 in both conventions, lambda*, collision rate and parse failures of a prediction file.
    Metrics(metrics::MetricsArgs),
    /// Draw predicted (green) and ground-truth (orange) trajectories on the camera image and in
    /// bird's-eye view.
    Viz(viz::VizArgs),
    /// Load a Qwen2.5-VL checkpoint and run one image + prompt: config, token count, image grid,
    /// top tokens, optional greedy decoding and tensor dump.
    Inspect(inspect::InspectArgs),
    /// Project a sample's LiDAR sweep into the front camera as a depth map (paper Algorithm 1).
    #[command(name = "project-lidar")]
    ProjectLidar(project_lidar::ProjectArgs),
    /// Plot L2 versus horizon for one or more reports.
    #[command(name = "plot-l2")]
    PlotL2(metrics::PlotArgs),
}

/// The command line as parsed and as `--help` shows it.
pub fn command() -> clap::Command {
    Cli::command().mut_subcommand("train", train::with_config_defaults).mut_subcommand("demo", demo::with_constants)
}

/// Parses `args` (program name first) and runs the subcommand.
pub fn run_from<I, T>(args: I) -> Result<()>
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    let cli = match command().try_get_matches_from(args).and_then(|m| Cli::from_arg_matches(&m)) {
        Ok(c) => c,
        Err(e) if matches!(e.kind(), clap::error::ErrorKind::DisplayHelp | clap::error::ErrorKind::DisplayVersion) => {
            e.print().context("printing help")?;
            return Ok(());
        }
        // clap's message starts with its own "error: ", and `main` adds one.
        Err(e) => {
            let message = e.to_string();
            return Err(anyhow::anyhow!("{}", message.trim_start_matches("error: ").trim_end()));
        }
    };
    init_tracing(cli.log.as_deref());
    let result = match cli.command {
        Command::Demo(a) => demo::run(a),
        Command::Synth(a) => synth::run(a),
        Command::Train(a) => train::run(*a),
        Command::Predict(a) => predict::predict_cmd(a),
        Command::Eval(a) => predict::eval_cmd(a),
        Command::Prepare(a) => prepare::run(a),
        Command::Metrics(a) => metrics::run(a),
        Command::Viz(a) => viz::run(a),
        Command::PlotL2(a) => metrics::plot(a),
        Command::ProjectLidar(a) => project_lidar::run(a),
        Command::Inspect(a) => inspect::run(a),
    };
    result.map_err(hints::with_hint)
}

fn init_tracing(flag: Option<&str>) {
    use tracing_subscriber::EnvFilter;
    let (asked, source) = match (flag, std::env::var("RUST_LOG")) {
        (Some(f), _) => (f.to_string(), "--log"),
        (None, Ok(env)) => (env, "RUST_LOG"),
        (None, Err(_)) => ("warn".to_string(), "the default"),
    };
    let filter = EnvFilter::try_new(&asked).unwrap_or_else(|e| {
        eprintln!("warning: {source} '{asked}' is not a log filter ({e}); logging warnings only");
        EnvFilter::new("warn")
    });
    // A second call (tests run several commands in one process) keeps the first subscriber.
    // Colours only on a terminal: a log file or a batch scheduler's output gets plain text.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_ansi(ansi).with_writer(std::io::stderr).try_init();
}

/// Parses `WxH`.
fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(|| format!("expected WxH, got '{s}'"))?;
    let p = |v: &str| v.trim().parse::<u32>().map_err(|_| format!("expected WxH with integers, got '{s}'"));
    Ok((p(w)?, p(h)?))
}

/// The folder a `--model` names: itself, or a hub id's snapshot in the HuggingFace cache
/// (downloaded there first when missing and `HF_HUB_OFFLINE` is unset).
fn model_dir(arg: &std::path::Path) -> Result<std::path::PathBuf> {
    use maxv1_model::hub::{HubEnv, ModelSource};
    let source = ModelSource::parse(&arg.to_string_lossy());
    HubEnv::from_env()
        .resolve(&source)?
        .with_context(|| "`tiny` is a preset to train from scratch (maxv1 train --model tiny), not a model to load")
}

/// Creates a folder and names it in the error.
fn create_dir(p: &std::path::Path) -> Result<()> {
    std::fs::create_dir_all(p).with_context(|| format!("creating {}", p.display()))
}

#[cfg(test)]
mod tests {
    use maxv1_train::config::TrainConfig;

    #[test]
    fn train_help_shows_the_configuration_defaults() {
        let mut cmd = super::command();
        let help = cmd.find_subcommand_mut("train").unwrap().render_long_help().to_string();
        // Each flag's entry: from its name to the next flag.
        let entry = |flag: &str| {
            help.split("\n      --")
                .find(|e| e.strip_prefix(flag).is_some_and(|r| r.starts_with([' ', '\n'])))
                .unwrap_or_else(|| panic!("{flag} is not in the help"))
                .to_string()
        };
        let d = TrainConfig::default();
        for (flag, default) in [
            ("batch-size", d.batch_size.to_string()),
            ("grad-accum", d.grad_accum.to_string()),
            ("epochs", d.epochs.to_string()),
            ("out", d.out.display().to_string()),
            ("max-steps", "none".into()),
            ("precision", "f32".into()),
        ] {
            let e = entry(flag);
            assert!(e.contains(&format!("[default: {default}]")), "--{flag}: {e}");
        }
        // Flags that are no configuration key get no invented default.
        assert!(!entry("resume").contains("[default"), "{}", entry("resume"));
    }

    #[test]
    fn demo_help_gives_the_world_and_epochs_the_demo_runs() {
        use maxv1_train::demo::{DEMO_EPOCHS, DEMO_QUICK_SCENES, DEMO_QUICK_STEPS, DEMO_SCENES};
        let help = super::command().find_subcommand_mut("demo").unwrap().render_help().to_string();
        let sizes = format!(
            "({} training + {} held-out scenes instead of {} + {})",
            DEMO_QUICK_SCENES.0, DEMO_QUICK_SCENES.1, DEMO_SCENES.0, DEMO_SCENES.1
        );
        assert!(help.contains(&sizes), "{help}");
        assert!(help.contains(&format!("(default {DEMO_EPOCHS}; {DEMO_QUICK_STEPS} steps with --quick)")), "{help}");
    }
}
