//! The evaluation report: every figure of `maxv1 metrics`, with the convention and protocol it
//! was computed under, as JSON and as a Markdown table in the layout of the paper's Table 1.

use std::collections::{BTreeMap, HashMap};

use maxv1_data::index::IndexRecord;
use maxv1_data::waypoints::{NUM_WAYPOINTS, Trajectory, TrajectoryFrame};
use serde::{Deserialize, Serialize};

use crate::collision::{CollisionAttribution, CollisionReport, FutureAgents, collision_attribution, collision_rates};
use crate::error::{EvalError, Result};
use crate::l2::{AxisErrors, Horizons, L2Table, Prediction, Protocol, axis_errors, evaluate};
use crate::predictions::{Joined, PredictionRecord, join};
use crate::rescale::{LambdaSpread, lambda_star, per_trajectory};
use crate::text::FailureKind;

/// Options of a report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReportOptions {
    /// Per-step mean protocol.
    pub protocol: Protocol,
    /// Horizon (s) of the lambda* fit: waypoints of steps k < 2 x horizon.
    pub horizon_s: usize,
    /// Evaluate the intersection when predictions and ground truth do not match one-to-one.
    pub allow_missing: bool,
}

impl Default for ReportOptions {
    fn default() -> Self {
        ReportOptions { protocol: Protocol::Valid, horizon_s: 3, allow_missing: false }
    }
}

/// L2 after scaling every prediction by lambda*.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rescaled {
    /// ST-P3 convention.
    pub l2_avg: Horizons,
    /// UniAD convention.
    pub l2_max: Horizons,
}

/// lambda* fitted on the steps up to one horizon, in both readings of the paper (see
/// [`crate::rescale`]), and the L2 after rescaling by each.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LambdaFit {
    /// Waypoints of steps `k < steps` are fitted (6: up to 3 s; 10: the whole 5 s).
    pub steps: usize,
    /// One lambda* for the whole set (`null` if every prediction is zero there).
    pub pooled: Option<f64>,
    /// L2 with every prediction scaled by `pooled`.
    pub pooled_l2: Option<Rescaled>,
    /// The distribution of each trajectory's own lambda*.
    pub per_trajectory: Option<LambdaSpread>,
    /// L2 with each prediction scaled by its own lambda* (unscaled where it has none).
    pub per_trajectory_l2: Option<Rescaled>,
}

fn lambda_fit(preds: &[Prediction], gts: &[Trajectory], steps: usize, protocol: Protocol) -> LambdaFit {
    let l2 = |scaled: &[Prediction]| {
        let t = evaluate(scaled, gts, protocol);
        Rescaled { l2_avg: t.l2_avg, l2_max: t.l2_max }
    };
    let pooled = lambda_star(preds, gts, steps);
    let own = per_trajectory(preds, gts, steps);
    let spread = LambdaSpread::of(&own);
    let own_scaled: Vec<Prediction> = preds.iter().zip(&own).map(|(p, l)| p.scaled(l.unwrap_or(1.0))).collect();
    LambdaFit {
        steps,
        pooled,
        pooled_l2: pooled.map(|l| l2(&preds.iter().map(|p| p.scaled(l)).collect::<Vec<_>>())),
        per_trajectory_l2: spread.as_ref().map(|_| l2(&own_scaled)),
        per_trajectory: spread,
    }
}

/// L2 of a subset (category, scene).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroupL2 {
    /// Samples in the group.
    pub n: usize,
    /// ST-P3 convention.
    pub l2_avg: Horizons,
    /// UniAD convention.
    pub l2_max: Horizons,
    /// The error along x and y (ST-P3 convention); `null` in reports written before it was.
    #[serde(default)]
    pub axes: Option<AxisErrors>,
}

/// The report of `maxv1 metrics`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// Per-step mean protocol.
    pub protocol: Protocol,
    /// Frame of predictions and ground truth.
    pub frame: TrajectoryFrame,
    /// Samples evaluated (successful predictions joined to ground truth).
    pub n_samples: usize,
    /// Ground-truth samples in the index.
    pub n_gt: usize,
    /// Ground-truth samples without a prediction.
    pub n_missing: usize,
    /// Predictions without ground truth.
    pub n_unmatched: usize,
    /// Tokens predicted more than once.
    pub n_duplicates: usize,
    /// Predictions that failed to parse (text baseline), left out of the L2 figures.
    pub n_failed: usize,
    /// Failures by kind.
    pub failed_by_type: BTreeMap<String, usize>,
    /// `n_failed / (n_samples + n_failed)`.
    #[serde(deserialize_with = "crate::l2::nan_if_null")]
    pub failure_rate: f64,
    /// ST-P3 convention.
    pub l2_avg: Horizons,
    /// UniAD convention.
    pub l2_max: Horizons,
    /// Per-step mean error.
    pub per_step: [Option<f64>; NUM_WAYPOINTS],
    /// The error along x (forward in the ego frame) and y (left), ST-P3 convention: whether a
    /// model's L2 is speed or steering; `null` in reports written before it was.
    #[serde(default)]
    pub axes: Option<AxisErrors>,
    /// Horizon (s) of the lambda* fit.
    pub horizon_s: usize,
    /// Optimal speed scale (`null` if the predictions are all zero).
    pub lambda_star: Option<f64>,
    /// `|lambda* - 1|`.
    pub lambda_deviation: Option<f64>,
    /// L2 of `lambda* x prediction`.
    pub rescaled: Option<Rescaled>,
    /// lambda* in both readings (pooled, per trajectory), fitted up to `horizon_s` and over all
    /// ten steps.
    #[serde(default)]
    pub lambda_fits: Vec<LambdaFit>,
    /// Collision rate (`null` without the dataset's annotations).
    pub collision: Option<CollisionReport>,
    /// The collision rate with one axis of the predictions from the ground truth: what the
    /// longitudinal and the lateral errors cause alone (`null` without the annotations, and in
    /// reports written before it was).
    #[serde(default)]
    pub collision_attribution: Option<CollisionAttribution>,
    /// Per heading category.
    pub by_category: BTreeMap<String, GroupL2>,
    /// Per scene.
    pub by_scene: BTreeMap<String, GroupL2>,
}

fn group(preds: &[Prediction], gts: &[Trajectory], protocol: Protocol) -> GroupL2 {
    let t: L2Table = evaluate(preds, gts, protocol);
    GroupL2 { n: preds.len(), l2_avg: t.l2_avg, l2_max: t.l2_max, axes: Some(axis_errors(preds, gts, protocol)) }
}

fn grouped(
    j: &Joined,
    gts: &[Trajectory],
    key: impl Fn(&IndexRecord) -> String,
    protocol: Protocol,
) -> BTreeMap<String, GroupL2> {
    let mut members: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for (i, r) in j.gt.iter().enumerate() {
        members.entry(key(r)).or_default().push(i);
    }
    members
        .into_iter()
        .map(|(k, idx)| {
            let p: Vec<Prediction> = idx.iter().map(|&i| j.preds[i]).collect();
            let g: Vec<Trajectory> = idx.iter().map(|&i| gts[i]).collect();
            (k, group(&p, &g, protocol))
        })
        .collect()
}

/// [`build_report`] with the collision rate against the annotations when `dataroot` holds one
/// nuScenes version folder (the zero-shot sets have none); also returns that version.
pub fn report_on_dataroot(
    gt: &[IndexRecord],
    preds: &[PredictionRecord],
    dataroot: &std::path::Path,
    opts: &ReportOptions,
) -> Result<(Report, Option<String>)> {
    let version = maxv1_data::nuscenes::resolve_version(dataroot, None).ok();
    let agents = version.as_deref().map(|v| crate::collision::load_future_agents(dataroot, Some(v))).transpose()?;
    Ok((build_report(gt, preds, agents.as_ref(), opts)?, version))
}

/// Builds the report. `agents` (future ground-truth boxes by sample token) enables the collision
/// rate; it needs ego-frame trajectories.
pub fn build_report(
    gt: &[IndexRecord],
    preds: &[PredictionRecord],
    agents: Option<&HashMap<String, FutureAgents>>,
    opts: &ReportOptions,
) -> Result<Report> {
    let j = join(gt, preds, opts.allow_missing)?;
    if j.gt.is_empty() {
        return Err(EvalError::Empty { gt: gt.len(), joined: j.gt.len(), failed: j.failed.len() });
    }
    let frames: Vec<TrajectoryFrame> = j.gt.iter().map(|r| r.frame).collect();
    let frame = frames[0];
    if frames.iter().any(|&f| f != frame) {
        return Err(EvalError::MixedFrames);
    }
    let gts: Vec<Trajectory> = j.gt.iter().map(|r| r.trajectory()).collect();
    let table = evaluate(&j.preds, &gts, opts.protocol);
    let lambda_fits: Vec<LambdaFit> = [2 * opts.horizon_s, NUM_WAYPOINTS]
        .into_iter()
        .map(|steps| lambda_fit(&j.preds, &gts, steps, opts.protocol))
        .collect();
    let (lambda, rescaled) = (lambda_fits[0].pooled, lambda_fits[0].pooled_l2.clone());
    let (collision, collision_attribution) = match agents {
        None => (None, None),
        Some(_) if frame != TrajectoryFrame::Ego => {
            return Err(EvalError::CollisionNeedsEgoFrame { frame: format!("{frame:?}").to_lowercase() });
        }
        Some(a) => {
            let empty = FutureAgents::default();
            let per: Vec<&FutureAgents> = j.gt.iter().map(|r| a.get(&r.sample_token).unwrap_or(&empty)).collect();
            let tokens: Vec<&str> = j.gt.iter().map(|r| r.sample_token.as_str()).collect();
            (
                Some(collision_rates(&j.preds, &gts, &per, &tokens, opts.protocol)),
                Some(collision_attribution(&j.preds, &gts, &per, &tokens, opts.protocol)),
            )
        }
    };
    let mut failed_by_type: BTreeMap<String, usize> =
        FailureKind::ALL.iter().map(|k| (k.name().to_string(), 0)).collect();
    for (_, k) in &j.failed {
        *failed_by_type.entry(k.name().to_string()).or_default() += 1;
    }
    let n_failed = j.failed.len();
    Ok(Report {
        protocol: opts.protocol,
        frame,
        n_samples: j.gt.len(),
        n_gt: gt.len(),
        n_missing: j.missing,
        n_unmatched: j.unmatched,
        n_duplicates: j.duplicates,
        n_failed,
        failed_by_type,
        failure_rate: n_failed as f64 / (j.gt.len() + n_failed) as f64,
        l2_avg: table.l2_avg,
        l2_max: table.l2_max,
        per_step: table.per_step,
        axes: Some(axis_errors(&j.preds, &gts, opts.protocol)),
        horizon_s: opts.horizon_s,
        lambda_star: lambda,
        lambda_deviation: lambda.map(|l| (l - 1.0).abs()),
        rescaled,
        lambda_fits,
        collision,
        collision_attribution,
        by_category: grouped(&j, &gts, |r| r.category.name().to_string(), opts.protocol),
        by_scene: grouped(&j, &gts, |r| r.scene.clone(), opts.protocol),
    })
}

/// The header of a Table-1 style Markdown table.
pub fn table_header() -> String {
    "| Method | L2_avg 1s | 2s | 3s | Avg. | L2_max 1s | 2s | 3s | Avg. |\n|---|---|---|---|---|---|---|---|---|".into()
}

/// One row of the table.
pub fn table_row(name: &str, l2_avg: &Horizons, l2_max: &Horizons) -> String {
    format!(
        "| {name} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |",
        l2_avg.at_1s, l2_avg.at_2s, l2_avg.at_3s, l2_avg.avg, l2_max.at_1s, l2_max.at_2s, l2_max.at_3s, l2_max.avg
    )
}

impl Report {
    /// The zero-shot table of the paper's Tables 5 and 6: L2_max (UniAD convention) of the raw
    /// predictions (lambda = 1) next to the rescaled ones, one row per reading of lambda* and
    /// fit horizon (per-trajectory rows show the median lambda*).
    pub fn zero_shot_markdown(&self, name: &str) -> String {
        let m = &self.l2_max;
        let mut s = String::from(
            "| Model | lambda | L2_max 1s | 2s | 3s | Avg. | lambda* | L2_max 1s | 2s | 3s | Avg. |\n|---|---|---|---|---|---|---|---|---|---|---|",
        );
        let raw = format!("1.00 | {:.2} | {:.2} | {:.2} | {:.2}", m.at_1s, m.at_2s, m.at_3s, m.avg);
        for f in &self.lambda_fits {
            let fit = format!("fit to {} s", f.steps / 2);
            let readings = [
                (format!("pooled, {fit}"), f.pooled, &f.pooled_l2),
                (
                    format!("per trajectory (median), {fit}"),
                    f.per_trajectory.as_ref().map(|p| p.median),
                    &f.per_trajectory_l2,
                ),
            ];
            for (reading, l, r) in readings {
                let scaled = match (l, r) {
                    (Some(l), Some(r)) => {
                        let r = &r.l2_max;
                        format!("{l:.2} | {:.2} | {:.2} | {:.2} | {:.2}", r.at_1s, r.at_2s, r.at_3s, r.avg)
                    }
                    _ => "- | - | - | - | -".into(),
                };
                s.push_str(&format!("\n| {name}, lambda* {reading} | {raw} | {scaled} |"));
            }
        }
        s
    }

    /// lambda* in words, one line per fit horizon: the pooled value and the spread of the
    /// per-trajectory ones.
    pub fn lambda_summary(&self) -> String {
        let lines: Vec<String> = self
            .lambda_fits
            .iter()
            .map(|f| {
                let pooled = f.pooled.map_or("undefined (every prediction is zero)".into(), |l| {
                    format!("{l:.4} (|lambda* - 1| = {:.4})", (l - 1.0).abs())
                });
                let own = f.per_trajectory.as_ref().map_or("none defined".into(), |p| {
                    format!(
                        "median {:.3}, 10-90 % {:.3}-{:.3}, mean |lambda* - 1| {:.3} over {} trajectories",
                        p.median, p.p10, p.p90, p.mean_deviation, p.n
                    )
                });
                format!("lambda* fitted up to {} s: pooled {pooled}; per trajectory {own}", f.steps / 2)
            })
            .collect();
        lines.join("\n")
    }

    /// The Markdown table of this report: the model row, the rescaled row when asked, the
    /// collision rate when computed, and a line naming the protocol and counts.
    pub fn markdown(&self, name: &str, with_rescaled: bool) -> String {
        let mut s = table_header();
        s.push('\n');
        s.push_str(&table_row(name, &self.l2_avg, &self.l2_max));
        if let (true, Some(r), Some(l)) = (with_rescaled, &self.rescaled, self.lambda_star) {
            s.push('\n');
            s.push_str(&table_row(&format!("{name} x lambda* ({l:.3})"), &r.l2_avg, &r.l2_max));
        }
        s.push_str(&format!(
            "\n\nL2 in metres; L2_avg = ST-P3 convention (mean over steps up to T), L2_max = UniAD convention (error at T); protocol `{}`; {} frame; {} samples",
            match self.protocol {
                Protocol::Valid => "valid (each step averaged over the samples where it exists)",
                Protocol::Uniad => "uniad (masked error divided by all samples)",
            },
            match self.frame {
                TrajectoryFrame::Ego => "ego",
                TrajectoryFrame::Lidar => "lidar",
            },
            self.n_samples
        ));
        if self.n_failed > 0 {
            let kinds: Vec<String> = self.failed_by_type.iter().map(|(k, v)| format!("{k} {v}")).collect();
            s.push_str(&format!(
                "; {} failed to parse ({:.1} %: {}), not scored",
                self.n_failed,
                100.0 * self.failure_rate,
                kinds.join(", ")
            ));
        }
        if self.n_missing + self.n_unmatched + self.n_duplicates > 0 {
            s.push_str(&format!(
                "; {} ground-truth samples without prediction, {} predictions without ground truth, {} duplicates",
                self.n_missing, self.n_unmatched, self.n_duplicates
            ));
        }
        s.push('.');
        if let Some(a) = &self.axes {
            let (x, y) = match self.frame {
                TrajectoryFrame::Ego => ("x (forward)", "y (left)"),
                TrajectoryFrame::Lidar => ("x", "y"),
            };
            s.push_str(&format!(
                "\nMean absolute error (m, ST-P3) along {x}: 1s {:.2} | 2s {:.2} | 3s {:.2}; along {y}: 1s {:.2} | 2s {:.2} | 3s {:.2}.",
                a.x.at_1s, a.x.at_2s, a.x.at_3s, a.y.at_1s, a.y.at_2s, a.y.at_3s
            ));
        }
        if let Some(c) = &self.collision {
            s.push_str(&format!(
                "\nCollision rate (%): 1s {:.2} | 2s {:.2} | 3s {:.2} | Avg. {:.2} ({} sample-steps skipped where the ground truth collides; {} colliding sample-steps in {} samples, listed in report.json's collision.hits).",
                100.0 * c.at_1s,
                100.0 * c.at_2s,
                100.0 * c.at_3s,
                100.0 * c.avg,
                c.skipped_gt_collisions,
                c.hits.len(),
                c.hits.iter().map(|h| h.sample_token.as_str()).collect::<std::collections::BTreeSet<_>>().len()
            ));
        }
        if let Some(a) = &self.collision_attribution {
            s.push_str(&format!(
                "\nCollision rate at 3 s (%) {}; report.json's collision_attribution has the rest.",
                a.in_words()
            ));
        }
        s
    }
}
