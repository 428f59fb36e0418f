//! The waypoint head (paper section "Next Waypoint Prediction"): the previous waypoint into the
//! placeholder's embedding on the input side, a hidden state to the next waypoint on the output
//! side.
//!
//! Coordinates are divided by [`COORD_SCALE`] inside the head (metres in the API): waypoints
//! reach ~50 m, and unit-scale inputs and outputs keep the MLPs' activations in range.

use std::path::Path;

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::activation::gelu;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;

use crate::error::{ModelError, Result};
use crate::export::{NamedTensor, normal, tensors_of};
use crate::keys::StoredShapes;
use crate::layers;
use crate::weights::{Weights, contiguous_transpose, param};

/// Metres per unit inside the waypoint head.
pub const COORD_SCALE: f32 = 10.0;

/// File of the head (and the RGB-D patch embedding is in the backbone's own file).
pub const HEAD_FILE: &str = "waypoint_head.safetensors";

/// Maps the previous waypoint into the embedding (input side) and a hidden state to a waypoint
/// (output side); both two-layer GELU MLPs of the LLM's width.
#[derive(Module, Debug)]
pub struct WaypointHead {
    enc1: Linear,
    enc2: Linear,
    dec1: Linear,
    dec2: Linear,
}

fn linear(key: &str, d_in: usize, d_out: usize, rng: &mut impl rand::Rng, device: &Device) -> Linear {
    // Xavier-normal weights, zero bias: unit-variance activations through both layers. Drawn in
    // PyTorch's [out, in] layout and transposed as a loaded head is, so a saved and reloaded
    // head holds the same values in the same layout and computes bit for bit the same.
    let std = (2.0 / (d_in + d_out) as f32).sqrt();
    let w = contiguous_transpose(Tensor::<2>::from_data(
        TensorData::new(normal(rng, d_in * d_out, std), [d_out, d_in]),
        device,
    ));
    let b = Tensor::<1>::zeros([d_out], device);
    Linear { weight: param(&format!("{key}.weight"), w), bias: Some(param(&format!("{key}.bias"), b)) }
}

/// The head's keys in [`HEAD_FILE`] are its module paths under this prefix.
const PREFIX: &str = "waypoint_head.";

impl WaypointHead {
    /// A fresh head for an LLM of width `d`, from `seed`.
    pub fn init(d: usize, seed: u64, device: &Device) -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut layer = |name: &str, d_in, d_out| linear(&format!("{PREFIX}{name}"), d_in, d_out, &mut rng, device);
        WaypointHead {
            enc1: layer("enc1", 2, d),
            enc2: layer("enc2", d, d),
            dec1: layer("dec1", d, d),
            dec2: layer("dec2", d, 2),
        }
    }

    /// A head for width `d` with unloaded parameters (see [`crate::layers`]).
    fn skeleton(d: usize, device: &Device) -> Self {
        let layer = |d_in, d_out| layers::linear(d_in, d_out, true, device);
        WaypointHead { enc1: layer(2, d), enc2: layer(d, d), dec1: layer(d, d), dec2: layer(d, 2) }
    }

    /// Loads a head saved by [`WaypointHead::export`].
    pub fn load(w: &mut Weights, d: usize, device: &Device) -> Result<Self> {
        w.load_module(WaypointHead::skeleton(d, device), PREFIX, &StoredShapes::default(), device)
    }

    /// Loads the head file of a Max-V1 checkpoint ([`HEAD_FILE`]); every tensor must be used.
    pub fn from_file(path: &Path, d: usize, device: &Device) -> Result<Self> {
        let mut hw = Weights::open_file(path)?;
        let head = WaypointHead::load(&mut hw, d, device)?;
        if let Some(k) = hw.unused("").first() {
            return Err(ModelError::BadConfig { path: path.to_path_buf(), reason: format!("unexpected tensor '{k}'") });
        }
        Ok(head)
    }

    /// The head's tensors (PyTorch layout).
    pub fn export(&self) -> Vec<NamedTensor> {
        let mut out = Vec::new();
        tensors_of(self, PREFIX, &StoredShapes::default(), &mut out);
        out
    }

    /// The device of the head's parameters.
    pub fn device(&self) -> Device {
        self.enc1.weight.val().device()
    }

    /// Previous waypoints (metres) -> embedding offsets. `[T, 2] -> [T, D]`
    pub fn encode(&self, prev: Tensor<2>) -> Tensor<2> {
        self.enc2.forward(gelu(self.enc1.forward(prev.div_scalar(COORD_SCALE))))
    }

    /// Hidden states -> waypoints (metres). `[T, D] -> [T, 2]`
    pub fn decode(&self, h: Tensor<2>) -> Tensor<2> {
        self.dec2.forward(gelu(self.dec1.forward(h))).mul_scalar(COORD_SCALE)
    }
}
