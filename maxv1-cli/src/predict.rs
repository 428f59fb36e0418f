//! `maxv1 predict` and `maxv1 eval`: a trained model on an index, its predictions, their
//! report and pictures.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Result;
use clap::Args;
use maxv1_data::index::{IndexRecord, read_index};
use maxv1_data::prompt::Description;
use maxv1_eval::pictures::Pictures;
use maxv1_eval::predictions::write_predictions;
use maxv1_eval::report::{ReportOptions, report_on_dataroot};
use maxv1_model::device::Placement;
use maxv1_model::hub::ModelSource;
use maxv1_train::predict::{Predicted, Trained};

use crate::metrics::{ProtocolArg, write_report};
use crate::placement::DeviceArgs;
use crate::progress::bar;

/// `i/n`: this process predicts every n-th sample starting at i.
fn parse_shard(s: &str) -> Result<(usize, usize), String> {
    let (i, n) = s.split_once('/').ok_or_else(|| format!("expected i/n, got '{s}'"))?;
    let (i, n): (usize, usize) =
        (i.parse().map_err(|_| format!("bad shard '{s}'"))?, n.parse().map_err(|_| format!("bad shard '{s}'"))?);
    if n == 0 || i >= n {
        return Err(format!("shard '{s}': need 0 <= i < n"));
    }
    Ok((i, n))
}

/// The model and the samples of `maxv1 predict` and `maxv1 eval`.
#[derive(Debug, Args)]
pub struct ModelOnIndex {
    /// A run folder of `maxv1 train` (its newest checkpoint), a checkpoint, `best/`, or a hub id
    /// of such a checkpoint.
    #[arg(long)]
    pub model: PathBuf,
    /// The index to predict (the ground truth for eval).
    #[arg(long)]
    pub index: PathBuf,
    /// Dataroot of its images (and, for eval, of the tables: collision rate, pictures).
    #[arg(long)]
    pub dataroot: PathBuf,
    /// Samples decoded and predicted in parallel, one chunk at a time: each sample runs its own
    /// forward passes on its own thread (not a padded tensor batch), so this sets how many
    /// threads and images are in memory at once.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// The prompt's scene description, as the model was trained: `scene` (the record's),
    /// `empty` (the paper's description ablation: the sentence with an empty field) or
    /// `omitted` (the sentence left out).
    #[arg(long, default_value = "scene")]
    pub description: Description,
    #[command(flatten)]
    pub placement: DeviceArgs,
}

/// Arguments of `maxv1 predict`.
#[derive(Debug, Args)]
pub struct PredictArgs {
    #[command(flatten)]
    pub input: ModelOnIndex,
    /// Output predictions (JSON Lines, maxv1-eval's format).
    #[arg(long)]
    pub out: PathBuf,
    /// Predict only contiguous part i of n (0-based) so n processes or GPUs split the set; the
    /// outputs concatenate (`cat pred.*.jsonl`) in index order.
    #[arg(long, value_parser = parse_shard)]
    pub shard: Option<(usize, usize)>,
}

/// Opens `--model` for inference on the placement's device.
fn open(model: &Path, placement: Placement) -> Result<Trained> {
    Ok(Trained::open(&ModelSource::parse(&model.to_string_lossy()), &placement.device()?)?)
}

/// Predicts `records` with an opened model, with a progress bar.
fn predict_all(
    t: &Trained,
    records: Vec<IndexRecord>,
    dataroot: &Path,
    batch: usize,
    description: Description,
) -> Result<Predicted> {
    let pb = bar(records.len(), "predict");
    let p = t.predict_index(records, dataroot, batch, description, &|k| pb.set_position(k as u64))?;
    pb.finish_and_clear();
    Ok(p)
}

fn shard_of(records: Vec<IndexRecord>, shard: Option<(usize, usize)>) -> Vec<IndexRecord> {
    match shard {
        None => records,
        Some((i, n)) => {
            let len = records.len();
            records.into_iter().skip(i * len / n).take((i + 1) * len / n - i * len / n).collect()
        }
    }
}

/// Runs `maxv1 predict`.
pub fn predict_cmd(a: PredictArgs) -> Result<()> {
    let i = &a.input;
    let l = open(&i.model, i.placement.placement())?;
    let records = shard_of(read_index(&i.index)?, a.shard);
    let t = Instant::now();
    let p = predict_all(&l, records, &i.dataroot, i.batch, i.description)?;
    write_predictions(&a.out, &p.records)?;
    let failed = p.records.iter().filter(|r| r.failed).count();
    println!(
        "{} predictions ({} unparsable) by {} in {:.1} s, {:.1} tokens per trajectory -> {}",
        p.records.len(),
        failed,
        l.dir.display(),
        t.elapsed().as_secs_f64(),
        p.tokens_per_trajectory,
        a.out.display()
    );
    Ok(())
}

/// Arguments of `maxv1 eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub input: ModelOnIndex,
    /// Output folder: pred.jsonl, report.json, pictures.
    #[arg(long)]
    pub out: PathBuf,
    /// Masking protocol.
    #[arg(long, value_enum, default_value = "valid")]
    pub protocol: ProtocolArg,
    /// Also print the L2 of lambda* x prediction (zero-shot tables).
    #[arg(long)]
    pub rescale: bool,
    /// Draw this many trajectory pictures (0: none).
    #[arg(long, default_value_t = 0)]
    pub viz: usize,
    #[command(flatten)]
    pub rig: crate::viz::RigArgs,
    /// Name of the row in the printed table.
    #[arg(long, default_value = "Max-V1 (maxv1)")]
    pub name: String,
}

/// Runs `maxv1 eval`: predict, then metrics (+ pictures).
pub fn eval_cmd(a: EvalArgs) -> Result<()> {
    crate::create_dir(&a.out)?;
    let i = &a.input;
    let l = open(&i.model, i.placement.placement())?;
    let gt = read_index(&i.index)?;
    let rig = a.rig.rig();
    if a.viz > 0 {
        maxv1_eval::pictures::check(&gt, &rig)?;
    }
    let t = Instant::now();
    let p = predict_all(&l, gt.clone(), &i.dataroot, i.batch, i.description)?;
    let pred_path = a.out.join("pred.jsonl");
    write_predictions(&pred_path, &p.records)?;
    let opts = ReportOptions { protocol: a.protocol.into(), ..Default::default() };
    let (report, nuscenes_version) = report_on_dataroot(&gt, &p.records, &i.dataroot, &opts)?;
    println!("{}", report.markdown(&a.name, a.rescale));
    if a.rescale {
        println!("\n{}\n{}", report.zero_shot_markdown(&a.name), report.lambda_summary());
    }
    println!(
        "{} samples in {:.1} s, {:.1} tokens per trajectory; predictions {}",
        p.records.len(),
        t.elapsed().as_secs_f64(),
        p.tokens_per_trajectory,
        pred_path.display()
    );
    write_report(&a.out.join("report.json"), &report)?;
    println!("report: {}", a.out.join("report.json").display());
    if a.viz > 0 {
        let out = a.out.join("viz");
        let pictures = Pictures {
            dataroot: &i.dataroot,
            version: nuscenes_version.as_deref(),
            index: &gt,
            preds: Some(&p.records),
            rig,
        };
        let files = maxv1_eval::pictures::draw(&pictures, &out, a.viz)?;
        println!("{} pictures in {}", files.len(), out.display());
    }
    Ok(())
}
