//! `maxv1 demo`: the arguments of [`maxv1_train::demo::run_demo`] and a printer of its events.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use maxv1_data::sampler::SamplingMode;
use maxv1_data::waypoints::HeadingCategory;
use maxv1_eval::report::{GroupL2, Report, table_header, table_row};
use maxv1_train::demo::{
    DEMO_EPOCHS, DEMO_QUICK_SCENES, DEMO_QUICK_STEPS, DEMO_SCENES, DemoConfig, DemoEvent, DemoObserver, DemoReport,
    run_demo,
};
use maxv1_train::trainer::Observer;

use crate::placement::DeviceArgs;
use crate::prepare::counts_line;
use crate::progress::bar;
use crate::train::{Progress, interrupt_flag};

/// Arguments of `maxv1 demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output folder (world, indexes, report.json).
    #[arg(long, default_value = "maxv1-demo")]
    pub out: PathBuf,
    /// A smaller world, for a fast look (its sizes: [`with_constants`]).
    #[arg(long)]
    pub quick: bool,
    /// World and training seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also train and evaluate the text baseline (waypoints as text, cross-entropy).
    #[arg(long)]
    pub with_text_baseline: bool,
    /// Training epochs (the defaults: [`with_constants`]).
    #[arg(long)]
    pub epochs: Option<usize>,
    #[command(flatten)]
    pub placement: DeviceArgs,
}

/// `maxv1 demo`'s help with the world sizes and epochs the demo runs, from its constants.
pub fn with_constants(cmd: clap::Command) -> clap::Command {
    let ((train, held_out), (quick_train, quick_held_out)) = (DEMO_SCENES, DEMO_QUICK_SCENES);
    cmd.mut_arg("quick", |a| {
        a.help(format!(
            "A smaller world ({quick_train} training + {quick_held_out} held-out scenes instead of {train} + {held_out}), for a fast look"
        ))
    })
    .mut_arg("epochs", |a| {
        a.help(format!("Training epochs (default {DEMO_EPOCHS}; {DEMO_QUICK_STEPS} steps with --quick)"))
    })
}

/// Prints the demo as it goes: a line or a table per stage, a bar while training.
struct Printer {
    training: Option<Progress>,
}

impl DemoObserver for Printer {
    fn event(&mut self, e: DemoEvent<'_>) {
        match e {
            DemoEvent::Stage(n, what) => println!("\n[{n}] {what}"),
            DemoEvent::World { summary: s, seconds } => println!(
                "    {} train + {} held-out scenes, {} samples in {seconds:.1} s ({}/{})",
                s.train_scenes.len(),
                s.val_scenes.len(),
                s.samples,
                s.dataroot.display(),
                s.version
            ),
            DemoEvent::Indexed { train, val, train_path, val_path } => {
                println!("    train: {} samples -> {}", train.len(), train_path.display());
                println!("    held out: {} samples -> {}", val.len(), val_path.display());
            }
            DemoEvent::Sampling { trainable, left_out, by_heading, sampler } => {
                println!(
                    "    train categories: {} ({left_out} with no valid future step left out)",
                    counts_line(trainable)
                );
                println!("    by the heading rule (yaw change >= 10 deg at 3 s): {}", counts_line(by_heading));
                println!(
                    "    drawn {}",
                    match sampler.mode {
                        SamplingMode::Uniform =>
                            "uniformly: every sample once an epoch (the paper's p = 1/n_i loses on this world)",
                        _ => "by balanced sampling: p = 1/n_i",
                    }
                );
                let counts = sampler.category_counts();
                for c in HeadingCategory::ALL {
                    let n = counts[c as usize];
                    if let Some(i) = trainable.iter().position(|r| r.category == c) {
                        let p = sampler.probability(i);
                        println!(
                            "    {:<8} n = {n:>4}   p(sample) = {p:.5}   p(category) = {:.2}",
                            c.name(),
                            p * n as f64
                        );
                    }
                }
            }
            DemoEvent::Training(cfg) => {
                println!(
                    "    {}, batch {}{}, AdamW lr {:.0e} (warmup {}, cosine), scheduled sampling p_ss {:.1} +{:.1}/epoch (cap {:.1}), {}",
                    match cfg.max_steps {
                        Some(n) => format!("{n} steps"),
                        None => format!("{} epoch(s)", cfg.epochs),
                    },
                    cfg.samples_per_step(),
                    match cfg.devices.len() {
                        0 | 1 => String::new(),
                        n => format!(" ({n} replicas x {} on {})", cfg.batch_size, cfg.backend),
                    },
                    cfg.lr,
                    cfg.warmup_steps,
                    cfg.scheduled_sampling.start,
                    cfg.scheduled_sampling.per_epoch,
                    cfg.scheduled_sampling.cap,
                    if cfg.balanced_sampling { "balanced sampling" } else { "uniform draws" }
                );
                self.training = Some(Progress::new(false, false));
            }
            DemoEvent::Trained { cfg, summary, seconds } => {
                self.training = None;
                println!(
                    "    {} steps in {seconds:.1} s ({:.1} samples/s); loss curve {}",
                    summary.steps,
                    (summary.steps * cfg.samples_per_step()) as f64 / seconds,
                    cfg.out.join("loss_curve.png").display()
                );
            }
            DemoEvent::TextDecoded { tokens_per_trajectory } => {
                println!("    text baseline: {tokens_per_trajectory:.1} tokens per trajectory (Max-V1: 10)")
            }
            DemoEvent::Evaluated(report) => print_table(report),
            DemoEvent::Pictures { files, dir, plot, loss_curve } => {
                println!("    {} pictures in {}", files.len(), dir.display());
                println!("    plot: {}", plot.display());
                println!("    loss curve: {}", loss_curve.display());
            }
            DemoEvent::Done { report, seconds } => {
                println!("\nreport: {}", report.display());
                println!("done in {seconds:.1} s");
            }
        }
    }

    fn trainer(&mut self) -> &mut dyn Observer {
        self.training.get_or_insert_with(|| Progress::new(false, false))
    }

    fn counter(&self, what: &'static str) -> Box<dyn Fn(usize, usize) + Sync> {
        let pb = bar(0, what);
        Box::new(move |done, total| {
            pb.set_length(total as u64);
            pb.set_position(done as u64);
            if done >= total {
                pb.finish_and_clear();
            }
        })
    }
}

/// The held-out table: every row in both conventions, lambda*, per category, collision rates.
fn print_table(r: &DemoReport) {
    let b = &r.baselines;
    let mut rows = vec![("zero trajectory", &b.zero), ("mean trajectory", &b.mean)];
    if let Some(t) = &r.text_baseline {
        rows.push(("text baseline (tiny)", t));
    }
    rows.push(("Max-V1 (tiny, maxv1)", &r.model));
    rows.push(("oracle (world params)", &b.oracle_world));
    println!("{}", table_header());
    for (name, r) in &rows {
        println!("{}", table_row(name, &r.l2_avg, &r.l2_max));
    }
    let m = &r.model;
    println!(
        "    L2 (m), ego frame, protocol valid; L2_avg = ST-P3 convention, L2_max = UniAD convention; {} held-out samples",
        m.n_samples
    );
    println!(
        "    Max-V1 vs mean trajectory: L2_avg {:.2} vs {:.2} m ({:+.0} %)",
        m.l2_avg.avg,
        b.mean.l2_avg.avg,
        100.0 * (m.l2_avg.avg / b.mean.l2_avg.avg - 1.0)
    );
    if let Some(t) = &r.text_baseline {
        println!("    text baseline: {} of {} answers unparsable ({:?})", t.n_failed, t.n_gt, t.failed_by_type);
    }
    if let (Some(l), Some(d)) = (m.lambda_star, m.lambda_deviation) {
        println!(
            "    lambda* of the model = {l:.3} (|lambda* - 1| = {d:.3}); L2_avg avg after rescaling {:.2} m",
            m.rescaled.as_ref().map_or(f64::NAN, |r| r.l2_avg.avg)
        );
    }
    let by_category = [("mean", &b.mean), ("Max-V1", m), ("oracle", &b.oracle_world)];
    println!("{}", per_category("L2_avg by category (m):", &by_category, |g| Some(g.l2_avg.avg)));
    // The lateral part is where a model that reads the speed but not the road's course shows.
    println!("{}", per_category("along y (left), 3 s (m):", &by_category, |g| g.axes.map(|a| a.y.at_3s)));
    for (name, r) in &rows {
        if let Some(c) = &r.collision {
            println!(
                "    collision rate {name:<22} 1s {:.2} %  2s {:.2} %  3s {:.2} %",
                100.0 * c.at_1s,
                100.0 * c.at_2s,
                100.0 * c.at_3s
            );
        }
    }
    // Whether a planner's collisions come from its speed or its steering.
    for (name, r) in [("mean trajectory", &b.mean), ("Max-V1", m)] {
        if let Some(a) = &r.collision_attribution {
            println!("    {name}, 3 s collision rate (%) {}", a.in_words());
        }
    }
}

/// A figure of each heading category's group of the held-out set (`NaN` where a report has
/// none), one column per report, with the number of samples in each category.
fn per_category(title: &str, reports: &[(&str, &Report)], figure: impl Fn(&GroupL2) -> Option<f64>) -> String {
    let mut s = format!("    {title:<24} {:>8}", "n");
    for (n, _) in reports {
        s += &format!(" {n:>8}");
    }
    for c in HeadingCategory::ALL {
        let Some(g) = reports[0].1.by_category.get(c.name()) else { continue };
        s += &format!("\n    {:<24} {:>8}", c.name(), g.n);
        for (_, r) in reports {
            let v = r.by_category.get(c.name()).and_then(&figure).unwrap_or(f64::NAN);
            s += &format!(" {v:>8.2}");
        }
    }
    s
}

/// Runs `maxv1 demo`.
pub fn run(a: DemoArgs) -> Result<()> {
    println!("maxv1 demo: Max-V1 on the embedded synthetic world -> {}", a.out.display());
    let c = DemoConfig {
        out: a.out,
        quick: a.quick,
        seed: a.seed,
        with_text_baseline: a.with_text_baseline,
        epochs: a.epochs,
        placement: a.placement.placement(),
    };
    let stop = interrupt_flag();
    stop.store(false, std::sync::atomic::Ordering::SeqCst);
    run_demo(&c, &mut Printer { training: None }, &stop)?;
    Ok(())
}
