//! Data parallelism over several devices, with Burn's own machinery: burn-train's
//! `MultiDevicesTrainStep` keeps one worker thread per device, forks the model onto it and runs
//! a micro-batch's forward and backward pass there. The gradients are then summed by
//! burn-optim's `GradientsAccumulator` either on the first (main) device, where the optimizer
//! runs (Burn's `ExecutionStrategy::MultiDevice(_, OptimMainDevice)`), or per device, each
//! parameter then updated on one of them (`OptimSharded`; see [`crate::gradients`]). This
//! crate's loop drives it and keeps its own sampling, scheduled sampling, logging and
//! checkpoints.
//!
//! Each step's micro-batches are numbered in the order the single-device loop would run them
//! and summed in that order, so `n` replicas with `grad_accum = a` give the same update as one
//! device with `grad_accum = n * a` (tested bit for bit on the CPU).

use burn::data::dataloader::{DataLoaderIterator, Progress};
use burn::data::dataset::DatasetError;
use burn::module::Module;
use burn::optim::{GradientsAccumulator, GradientsParams, MultiGradientsParams};
use burn::tensor::{Device, ExecutionError};
use burn::train::train::MultiDevicesTrainStep;
use burn::train::{InferenceStep, ItemLazy, TrainOutput, TrainStep};
use maxv1_model::planner::MaxV1;

use crate::error::{Result, TrainError};
use crate::gradients::{MultiDeviceOptim, StepGradients};
use crate::micro_batch::{MicroBatch, MicroOutcome, batch_loss, micro_step};

/// The model as burn-train's workers see it.
#[derive(Module, Debug)]
pub struct Replica {
    /// The model.
    pub model: MaxV1,
}

/// A micro-batch's outcome, or why it has none (a worker cannot return an error).
#[derive(Debug)]
pub struct WorkerItem(pub std::result::Result<MicroOutcome, String>);

impl ItemLazy for WorkerItem {
    fn sync(self) -> std::result::Result<Self, ExecutionError> {
        Ok(self)
    }
}

impl TrainStep for Replica {
    type Input = MicroBatch;
    type Output = WorkerItem;

    fn step(&self, item: MicroBatch) -> TrainOutput<WorkerItem> {
        match micro_step(&self.model, &item) {
            Ok((grads, outcome)) => TrainOutput { grads, item: WorkerItem(Ok(outcome)) },
            Err(e) => TrainOutput { grads: GradientsParams::new(), item: WorkerItem(Err(e.to_string())) },
        }
    }
}

/// Required by burn-train's `LearnerModel` bound on the workers' model; this crate validates
/// with maxv1-eval's metrics instead, so only the tests call it.
impl InferenceStep for Replica {
    type Input = MicroBatch;
    type Output = WorkerItem;

    /// The micro-batch's loss without gradients.
    fn step(&self, item: MicroBatch) -> WorkerItem {
        let r = batch_loss(&self.model.valid(), &item).map(|(_, outcome)| outcome);
        WorkerItem(r.map_err(|e| e.to_string()))
    }
}

/// burn-train's workers pull their input from data-loader iterators: this one hands over the
/// micro-batch of one round.
struct OneRound(Option<MicroBatch>);

impl Iterator for OneRound {
    type Item = std::result::Result<MicroBatch, DatasetError>;
    fn next(&mut self) -> Option<Self::Item> {
        self.0.take().map(Ok)
    }
}

impl DataLoaderIterator<MicroBatch> for OneRound {
    fn progress(&self) -> Progress {
        Progress::new(usize::from(self.0.is_none()), 1, None)
    }
}

/// Where a step's micro-batches run: on the model's own device, or on several devices.
pub enum Executor {
    /// One device, micro-batches one after the other.
    Single,
    /// One replica per device (Burn's multi-device train step).
    Parallel {
        /// The workers.
        workers: MultiDevicesTrainStep<Replica>,
        /// The replicas' devices; the first holds the model.
        devices: Vec<Device>,
        /// Where the gradients are summed and the optimizer runs.
        optim: MultiDeviceOptim,
    },
}

impl Executor {
    /// `devices[0]` is the main device; one device is [`Executor::Single`].
    pub fn new(devices: &[Device], optim: MultiDeviceOptim) -> Executor {
        match devices {
            [] | [_] => Executor::Single,
            _ => Executor::Parallel { workers: MultiDevicesTrainStep::new(devices), devices: devices.to_vec(), optim },
        }
    }

    /// Replicas a step's micro-batches are spread over.
    pub fn replicas(&self) -> usize {
        match self {
            Executor::Single => 1,
            Executor::Parallel { devices, .. } => devices.len(),
        }
    }

    /// Runs every micro-batch of a step (their count a multiple of [`Executor::replicas`]),
    /// shows `check` each outcome in micro-batch order (an error stops the step) and returns
    /// the summed gradients. Micro-batch `m` runs on replica `m % replicas`.
    pub fn run(
        &self,
        model: &MaxV1,
        batches: Vec<MicroBatch>,
        check: &mut dyn FnMut(&MicroOutcome) -> Result<()>,
    ) -> Result<StepGradients> {
        match self {
            Executor::Single => {
                // One micro-batch's gradients at a time, added to the running sum.
                let mut sum = GradientsAccumulator::new();
                for b in &batches {
                    let (grads, outcome) = micro_step(model, b)?;
                    check(&outcome)?;
                    sum.accumulate(model, grads);
                }
                Ok(StepGradients::Main(sum.grads()))
            }
            Executor::Parallel { workers, devices, optim } => {
                let replicas = devices.len();
                let shards = if *optim == MultiDeviceOptim::Sharded { replicas } else { 1 };
                let mut sums: Vec<GradientsAccumulator<MaxV1>> =
                    (0..shards).map(|_| GradientsAccumulator::new()).collect();
                let mut rest = batches.into_iter();
                let replica = Replica { model: model.clone() };
                loop {
                    let round: Vec<MicroBatch> = rest.by_ref().take(replicas).collect();
                    if round.is_empty() {
                        break;
                    }
                    let n = round.len();
                    let mut feeds: Vec<Box<dyn DataLoaderIterator<MicroBatch>>> =
                        round.into_iter().map(|b| Box::new(OneRound(Some(b))) as Box<_>).collect();
                    feeds.extend((n..replicas).map(|_| Box::new(OneRound(None)) as Box<_>));
                    let (outputs, _) = workers
                        .step(&mut feeds, &replica)
                        .map_err(|e| TrainError::Parallel { reason: e.to_string() })?;
                    let mut done = Vec::with_capacity(n);
                    for out in outputs {
                        let outcome = out.output.item.0.map_err(|reason| TrainError::Parallel { reason })?;
                        done.push((out.output.grads, outcome));
                    }
                    // Workers answer in the order they finish: sum in the single-device order.
                    done.sort_by_key(|(_, o)| o.index);
                    for (grads, outcome) in done {
                        check(&outcome)?;
                        match optim {
                            MultiDeviceOptim::Main => sums[0].accumulate(model, grads.to_device(&devices[0], model)),
                            // Each replica's sum stays on its device.
                            MultiDeviceOptim::Sharded => sums[outcome.index % replicas].accumulate(model, grads),
                        }
                    }
                }
                Ok(match optim {
                    MultiDeviceOptim::Main => StepGradients::Main(sums[0].grads()),
                    MultiDeviceOptim::Sharded => StepGradients::Sharded {
                        grads: MultiGradientsParams {
                            grads: sums.iter_mut().zip(devices).map(|(s, d)| (s.grads(), d.clone())).collect(),
                        },
                        main: devices[0].clone(),
                    },
                })
            }
        }
    }
}
