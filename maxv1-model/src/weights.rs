//! Reading a HuggingFace checkpoint folder: `model.safetensors`, or the shards listed in
//! `model.safetensors.index.json`, memory-mapped; bf16 / f32 tensors checked as they are taken
//! and decoded straight into the float type of the device they are loaded onto (a bf16
//! checkpoint on a bf16 device keeps its stored values, with no f32 copy between), a module's
//! parameters at their first use. Both key spellings are accepted
//! (`visual.*` / `model.*` of the hub files and `model.visual.*` / `model.language_model.*` of
//! transformers' in-memory names). A module is loaded by one walk over its tree
//! ([`Weights::load_module`]): every parameter is taken by its path, at most once and with its
//! expected shape, and [`Weights::unused`] lists what was not;
//! [`Weights::check_unused`] is the rule for what a checkpoint may hold beyond the architecture.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::tensor::{Device, Element, FloatDType, Tensor, TensorData, bf16};
use rayon::prelude::*;
use safetensors::{Dtype, SafeTensors};

use crate::error::{ModelError, Result};
use crate::keys::{ModulePath, StoredShapes, hub_key};

/// Where one tensor lives: its file, dtype, shape and byte range in the mapping.
#[derive(Debug, Clone)]
struct Entry {
    file: usize,
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: std::ops::Range<usize>,
}

/// A checked tensor still in its file's mapping, decoded when its values are first needed: a
/// loaded parameter holds one until its first use ([`Weights::load_module`]), as transformers'
/// `from_pretrained` keeps views of the mapped shards and reads them at the first forward.
struct Mapped {
    map: Arc<memmap2::Mmap>,
    /// bf16, else f32 (the dtypes [`Weights::checked`] lets through).
    bf16: bool,
    bytes: std::ops::Range<usize>,
    /// `Some((r, c))`: decoded as the transpose of the row-major `r x c` matrix.
    rows_cols: Option<(usize, usize)>,
}

impl Mapped {
    /// The values as `T`: straight from the mapped bytes into the one buffer that is kept, so a
    /// decode holds at most the mapped pages of this tensor besides the weights.
    fn decode<T: Kept>(&self) -> Vec<T> {
        let data = &self.map[self.bytes.clone()];
        // The tensor's pages in one call instead of a fault per page (Linux 5.14+; elsewhere
        // the reads below fault them in).
        #[cfg(target_os = "linux")]
        let _ = self.map.advise_range(memmap2::Advice::PopulateRead, self.bytes.start, self.bytes.len());
        let values = if self.bf16 {
            convert(&words::<u16>(data), self.rows_cols, |v| T::from_bf16_bits(u16::from_le(v)))
        } else {
            convert(&words::<u32>(data), self.rows_cols, |v| T::from_f32(f32::from_bits(u32::from_le(v))))
        };
        // The bytes are copied out: let the kernel drop their pages, so the mapped checkpoint
        // never becomes resident in full next to the weights built from it.
        #[cfg(unix)]
        // SAFETY: a read-only, file-backed mapping, and no reference into these pages outlives
        // this function; a later read (e.g. a tensor sharing the edge page) faults them back in
        // from the file.
        let _ = unsafe {
            self.map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, self.bytes.start, self.bytes.len())
        };
        values
    }

    /// The values with `shape`, in the float type `device` computes in.
    fn data(&self, shape: Vec<usize>, device: &Device) -> TensorData {
        match device.settings().float_dtype {
            FloatDType::BF16 => TensorData::new(self.decode::<bf16>(), shape),
            _ => TensorData::new(self.decode::<f32>(), shape),
        }
    }

    /// A trainable parameter ([`param`]'s id) of this tensor, decoded onto the device it is on
    /// when first used. Cloning the parameter shares the decode: it runs once.
    fn lazy_param<const D: usize>(self, key: &str, shape: burn::tensor::Shape, device: &Device) -> Param<Tensor<D>> {
        let dims = shape.to_vec();
        let init = move |device: &Device, grad: bool| {
            Tensor::from_data(self.data(dims, device), device).set_require_grad(grad)
        };
        Param::uninitialized(param_id(key), init, device.clone(), true, shape)
    }
}

/// The tensors of a checkpoint, by canonical key (hub spelling). Each file's header is parsed
/// once, at [`Weights::open`]; taking a tensor only reads its bytes from the mapping.
pub struct Weights {
    files: Vec<(PathBuf, Arc<memmap2::Mmap>)>,
    keys: BTreeMap<String, Entry>,
    taken: BTreeSet<String>,
}

impl std::fmt::Debug for Weights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Weights").field("tensors", &self.keys.len()).field("taken", &self.taken.len()).finish()
    }
}

fn bad(path: &Path, reason: impl Into<String>) -> ModelError {
    ModelError::BadConfig { path: path.to_path_buf(), reason: reason.into() }
}

/// A trainable parameter whose [`ParamId`] is a hash of its checkpoint key, not a random number:
/// the optimizer state saved with a training checkpoint is keyed by these ids, so a resumed run
/// finds each moment again although its parameters were created anew.
pub fn param<const D: usize>(key: &str, tensor: Tensor<D>) -> Param<Tensor<D>> {
    let mut p = Param::from_tensor(tensor);
    p.id = param_id(key);
    p
}

/// The id of the parameter of checkpoint key `key` (see [`param`]).
fn param_id(key: &str) -> ParamId {
    ParamId::from(stable_hash(key))
}

/// `t^T` as a fresh row-major tensor (not a view).
pub fn contiguous_transpose(t: Tensor<2>) -> Tensor<2> {
    let [r, c] = t.dims();
    let device = t.device();
    let v = t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 data");
    Tensor::from_data(TensorData::new(transpose(&v, r, c), [c, r]), &device)
}

/// The transpose of a row-major `r x c` matrix.
pub(crate) fn transpose(v: &[f32], r: usize, c: usize) -> Vec<f32> {
    convert(v, Some((r, c)), |x| x)
}

/// Side of the square tiles of a transpose: 32 x 32 values (4 KiB in f32) stay in the L1 cache,
/// where an element-by-element transpose misses it on every write.
const TILE: usize = 32;
/// Output rows (input columns) per task of a transpose, a multiple of [`TILE`].
const BAND: usize = 8 * TILE;
/// Elements per task of a straight conversion (large enough to amortise the scheduling).
const CHUNK: usize = 1 << 16;

/// A float type a tensor is kept in once it is read: f32, or bf16 on a device that computes in
/// bf16, where a bf16 checkpoint's values are kept as they are stored (no f32 copy of the model
/// between the file and the weights).
pub(crate) trait Kept: Element + bytemuck::Zeroable + Send + Sync {
    /// A value stored in f32.
    fn from_f32(v: f32) -> Self;
    /// A value stored in bf16, by its bits.
    fn from_bf16_bits(bits: u16) -> Self;
}

impl Kept for f32 {
    fn from_f32(v: f32) -> f32 {
        v
    }
    /// bf16 is the top half of an f32.
    fn from_bf16_bits(bits: u16) -> f32 {
        f32::from_bits((bits as u32) << 16)
    }
}

impl Kept for bf16 {
    /// Rounded to nearest even, as PyTorch's `.to(torch.bfloat16)`.
    fn from_f32(v: f32) -> bf16 {
        bf16::from_f32(v)
    }
    fn from_bf16_bits(bits: u16) -> bf16 {
        bf16::from_bits(bits)
    }
}

/// `src` mapped by `f`, as it is or (with `rows_cols`) transposed, on every core; monomorphised
/// per source and target type so each loop compiles to straight-line code. The output comes
/// zeroed from the allocator (fresh pages, not a pass of writes), so its pages are first
/// touched by the tasks that fill them, on every core.
fn convert<S: Copy + Sync, T: Kept>(src: &[S], rows_cols: Option<(usize, usize)>, f: impl Fn(S) -> T + Sync) -> Vec<T> {
    let mut out: Vec<T> = bytemuck::zeroed_vec(src.len());
    match rows_cols {
        None => out.par_chunks_mut(CHUNK).zip(src.par_chunks(CHUNK)).for_each(|(o, s)| {
            for (o, &s) in o.iter_mut().zip(s) {
                *o = f(s);
            }
        }),
        // `out` is `c x r`: each task writes a band of BAND of its rows (BAND columns of the
        // input).
        Some((r, c)) if r > 0 => out
            .par_chunks_mut(BAND * r)
            .enumerate()
            .for_each(|(band, o)| transpose_band(src, (r, c), band * BAND, o, &f)),
        Some(_) => {}
    }
    out
}

/// Columns `j0..` of the row-major `r x c` matrix `src`, mapped by `f`, as the rows of `o`
/// (`o.len() / r` of them), TILE input rows at a time and a TILE x TILE tile at a time through a
/// buffer in L1, so that each cache line of the input and the output is read or written whole,
/// at once. (Reading or writing a tile in place strides by whole rows; at the checkpoints'
/// power-of-two widths those lines fall in one cache set and evict each other.) The band reads
/// `o.len() / r` values of each input row it passes, not one line: the mapping's 4 KiB pages then
/// cost a TLB miss per that many values instead of per 64 bytes.
fn transpose_band<S: Copy, T: Kept>(src: &[S], (r, c): (usize, usize), j0: usize, o: &mut [T], f: impl Fn(S) -> T) {
    let width = o.len() / r;
    let mut tile = [T::default(); TILE * TILE];
    for i0 in (0..r).step_by(TILE) {
        let height = TILE.min(r - i0);
        for t0 in (0..width).step_by(TILE) {
            let t_width = TILE.min(width - t0);
            for di in 0..height {
                let row = &src[(i0 + di) * c + j0 + t0..][..t_width];
                for (dj, &s) in row.iter().enumerate() {
                    tile[dj * TILE + di] = f(s);
                }
            }
            for dj in 0..t_width {
                o[(t0 + dj) * r + i0..][..height].copy_from_slice(&tile[dj * TILE..][..height]);
            }
        }
    }
}

/// A tensor's bytes as values of `W`: the mapping itself where it is aligned for `W` (the
/// safetensors writers align each tensor to its type), else an aligned copy.
fn words<W: bytemuck::Pod>(bytes: &[u8]) -> std::borrow::Cow<'_, [W]> {
    match bytemuck::try_cast_slice(bytes) {
        Ok(words) => std::borrow::Cow::Borrowed(words),
        Err(_) => std::borrow::Cow::Owned(bytemuck::pod_collect_to_vec(bytes)),
    }
}

/// FNV-1a: stable across runs, platforms and Rust versions (unlike `DefaultHasher`).
pub fn stable_hash(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3))
}

/// A name without folders, `..` or a root: a file directly inside the folder it is read from.
fn is_plain_file_name(name: &str) -> bool {
    let mut parts = Path::new(name).components();
    matches!((parts.next(), parts.next()), (Some(std::path::Component::Normal(_)), None))
}

impl Weights {
    /// Opens every safetensors file of a checkpoint folder.
    pub fn open(dir: &Path) -> Result<Weights> {
        let index = dir.join("model.safetensors.index.json");
        let names: Vec<String> = if index.is_file() {
            let text = std::fs::read_to_string(&index).map_err(|e| bad(&index, e.to_string()))?;
            let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(&index, e.to_string()))?;
            let map = v.get("weight_map").and_then(|m| m.as_object()).ok_or_else(|| bad(&index, "no weight_map"))?;
            let names: Vec<String> = map
                .values()
                .filter_map(|f| f.as_str().map(String::from))
                .collect::<BTreeSet<_>>()
                .into_iter()
                .collect();
            // Shard names are file names in the checkpoint folder, never paths out of it.
            if let Some(n) = names.iter().find(|n| !is_plain_file_name(n)) {
                return Err(bad(
                    &index,
                    format!("weight_map names shard '{n}', which is not a file name in the folder"),
                ));
            }
            names
        } else {
            vec!["model.safetensors".into()]
        };
        Weights::open_files(names.iter().map(|n| dir.join(n)))
    }

    /// Opens one safetensors file.
    pub fn open_file(path: &Path) -> Result<Weights> {
        Weights::open_files(std::iter::once(path.to_path_buf()))
    }

    fn open_files(paths: impl Iterator<Item = PathBuf>) -> Result<Weights> {
        let mut w = Weights { files: Vec::new(), keys: BTreeMap::new(), taken: BTreeSet::new() };
        for path in paths {
            let f = std::fs::File::open(&path).map_err(|e| bad(&path, e.to_string()))?;
            // SAFETY: read-only mapping of a checkpoint file for the lifetime of `Weights`.
            let map = unsafe { memmap2::Mmap::map(&f) }.map_err(|e| bad(&path, e.to_string()))?;
            let st = SafeTensors::deserialize(&map).map_err(|e| bad(&path, e.to_string()))?;
            let file = w.files.len();
            let base = map.as_ptr() as usize;
            for (key, view) in st.tensors() {
                // The view borrows the mapping: its offset from the mapping's start is stable.
                let start = view.data().as_ptr() as usize - base;
                let entry = Entry {
                    file,
                    dtype: view.dtype(),
                    shape: view.shape().to_vec(),
                    bytes: start..start + view.data().len(),
                };
                if w.keys.insert(hub_key(&key), entry).is_some() {
                    return Err(bad(&path, format!("tensor '{key}' appears twice in the checkpoint")));
                }
            }
            drop(st);
            w.files.push((path, Arc::new(map)));
        }
        Ok(w)
    }

    /// The stored shape of `key`, if the checkpoint has it.
    pub fn shape(&self, key: &str) -> Option<&[usize]> {
        self.keys.get(key).map(|e| e.shape.as_slice())
    }

    /// Takes tensor `key` (hub spelling) onto `device`, in its float type, checking its shape.
    pub fn take<const D: usize>(&mut self, key: &str, shape: [usize; D], device: &Device) -> Result<Tensor<D>> {
        let data = self.checked_as(key, &shape, false)?.data(shape.to_vec(), device);
        Ok(Tensor::from_data(data, device))
    }

    fn check_shape(&self, key: &str, shape: &[usize]) -> Result<()> {
        match self.keys.get(key) {
            None => Err(self.missing(key, Some(shape))),
            Some(e) if e.shape != shape => Err(ModelError::ShapeMismatch {
                key: key.into(),
                file: self.files[e.file].0.clone(),
                found: e.shape.clone(),
                expected: shape.to_vec(),
            }),
            Some(_) => Ok(()),
        }
    }

    /// The error for a tensor that is not there, naming the checkpoint.
    fn missing(&self, key: &str, expected: Option<&[usize]>) -> ModelError {
        ModelError::MissingTensor { key: key.into(), origin: self.origin(), expected: expected.map(<[usize]>::to_vec) }
    }

    /// The checkpoint: its file, or its folder when sharded.
    fn origin(&self) -> PathBuf {
        match &self.files[..] {
            [(file, _)] => file.clone(),
            files => files.first().and_then(|(f, _)| f.parent()).map(Path::to_path_buf).unwrap_or_default(),
        }
    }

    /// Takes tensor `key` (hub spelling) of any shape: its shape and its values as f32.
    pub fn take_values(&mut self, key: &str) -> Result<(Vec<usize>, Vec<f32>)> {
        self.decode::<f32>(key, false)
    }

    /// Decodes `key` to `T`, transposing it on the way when asked (a tensor `[r, ...]` as the
    /// matrix `[r, rest]`).
    fn decode<T: Kept>(&mut self, key: &str, transposed: bool) -> Result<(Vec<usize>, Vec<T>)> {
        let (shape, mapped) = self.checked(key, transposed)?;
        Ok((shape, mapped.decode()))
    }

    /// Checks `key`'s dtype and byte length and takes it, still in the mapping: its shape and
    /// where its bytes are. Every error a tensor can give is found here, so a [`Mapped`] always
    /// decodes.
    fn checked(&mut self, key: &str, transposed: bool) -> Result<(Vec<usize>, Mapped)> {
        let e = self.keys.get(key).ok_or_else(|| self.missing(key, None))?;
        let bad_tensor =
            |reason: String| ModelError::BadTensor { key: key.into(), file: self.files[e.file].0.clone(), reason };
        if self.taken.contains(key) {
            return Err(bad_tensor("taken twice".into()));
        }
        let n: usize = e.shape.iter().product();
        let width = match e.dtype {
            Dtype::F32 => 4,
            Dtype::BF16 => 2,
            other => {
                return Err(bad_tensor(format!("has dtype {other:?}; bf16 and f32 are supported")));
            }
        };
        if e.bytes.len() != n * width {
            return Err(bad_tensor(format!("has {} bytes for shape {:?}", e.bytes.len(), e.shape)));
        }
        let rows_cols = match (transposed, e.shape.as_slice()) {
            (true, &[r, ref rest @ ..]) if !rest.is_empty() => Some((r, rest.iter().product())),
            (true, other) => return Err(bad_tensor(format!("of shape {other:?} is not a matrix"))),
            (false, _) => None,
        };
        let mapped = Mapped {
            map: self.files[e.file].1.clone(),
            bf16: e.dtype == Dtype::BF16,
            bytes: e.bytes.clone(),
            rows_cols,
        };
        let shape = e.shape.clone();
        self.taken.insert(key.to_string());
        Ok((shape, mapped))
    }

    /// [`Weights::checked`] of `key`, which must be stored with shape `stored` (a linear weight
    /// then read transposed into Burn's layout).
    fn checked_as(&mut self, key: &str, stored: &[usize], linear_weight: bool) -> Result<Mapped> {
        self.check_shape(key, stored)?;
        Ok(self.checked(key, linear_weight)?.1)
    }

    /// Loads every parameter of `skeleton` (a module built with unloaded parameters) from its
    /// checkpoint key: its path under `prefix` in the hub's spelling, linear weights transposed
    /// from PyTorch's `[out, in]` (see [`crate::keys`]). Each tensor's shape, dtype and size is
    /// checked now; missing tensors are all named in one error, a misshapen or unreadable one
    /// stops the walk. Its values are decoded at the parameter's first use, as transformers
    /// reads its mapped shards at the first forward: loading returns once the checkpoint is
    /// checked, and a tensor the model never uses is never read ([`materialize`] reads them all
    /// now). The mapping lives as long as a parameter not yet decoded.
    pub fn load_module<M: Module>(
        &mut self,
        skeleton: M,
        prefix: &str,
        stored: &StoredShapes,
        device: &Device,
    ) -> Result<M> {
        let mut loader =
            Loader { w: self, prefix, stored, device, path: ModulePath::default(), missing: Vec::new(), error: None };
        let module = skeleton.map(&mut loader);
        let Loader { mut missing, error, .. } = loader;
        match (error, missing.len()) {
            (Some(e), _) => Err(e),
            (None, 0) => Ok(module),
            (None, 1) => {
                let (key, shape) = missing.remove(0);
                Err(self.missing(&key, Some(&shape)))
            }
            (None, _) => Err(ModelError::MissingTensors { origin: self.origin(), keys: missing }),
        }
    }

    /// Keys starting with `prefix` that were never taken.
    pub fn unused(&self, prefix: &str) -> Vec<String> {
        self.keys.keys().filter(|k| k.starts_with(prefix) && !self.taken.contains(*k)).cloned().collect()
    }

    /// The rule for tensors the checkpoint of `dir` holds but the Qwen2.5-VL architecture did
    /// not take, once the model is loaded. One kind is skipped, as transformers does: an
    /// `lm_head.weight` beside `tie_word_embeddings = true` (transformers ties the head to the
    /// embedding after loading, so its stored values are never used); it is returned, to be
    /// reported. Any other tensor is refused, naming it: an extra tensor means the folder is
    /// not the architecture its config.json describes (another model class, a LoRA adapter
    /// saved into it, a wrong `num_hidden_layers`), and loading it anyway would be silently wrong.
    pub fn check_unused(&self, dir: &Path, tied: bool) -> Result<Vec<String>> {
        let (skipped, refused): (Vec<String>, Vec<String>) =
            self.unused("").into_iter().partition(|k| tied && k == "lm_head.weight");
        if !refused.is_empty() {
            return Err(ModelError::UnusedTensors { origin: dir.to_path_buf(), keys: refused });
        }
        Ok(skipped)
    }
}

/// Decodes every parameter of `module` still in its checkpoint's mapping
/// ([`Weights::load_module`] defers each to its first use), for a caller that wants the cost of
/// reading the checkpoint paid now, or the model's memory resident before it runs.
pub fn materialize<M: Module>(module: &M) {
    struct Touch;
    impl ModuleVisitor for Touch {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            // The stored value, not a LoRA-merged one: reading it is what initializes.
            drop(p.base());
        }
    }
    module.visit(&mut Touch);
}

/// The walk of [`Weights::load_module`]: each parameter replaced by its checkpoint tensor.
struct Loader<'a> {
    w: &'a mut Weights,
    prefix: &'a str,
    stored: &'a StoredShapes,
    device: &'a Device,
    path: ModulePath,
    missing: Vec<(String, Vec<usize>)>,
    error: Option<ModelError>,
}

impl ModuleMapper for Loader<'_> {
    fn enter_module(&mut self, name: &str, container: &str) {
        self.path.enter(name, container);
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.exit();
    }
    fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
        if self.error.is_some() {
            return p;
        }
        let key = self.path.key(self.prefix);
        let shape = p.lazy_shape();
        let linear_weight = self.path.is_linear_weight();
        let stored = self.stored.of(&key, shape.as_slice(), linear_weight);
        match self.w.checked_as(&key, &stored, linear_weight) {
            Ok(mapped) => mapped.lazy_param(&key, shape, self.device),
            Err(ModelError::MissingTensor { .. }) => {
                self.missing.push((key, stored));
                p
            }
            Err(e) => {
                self.error = Some(e);
                p
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use safetensors::tensor::TensorView;

    use super::*;

    #[test]
    fn shard_names_stay_in_the_folder() {
        let d = tempfile::tempdir().unwrap();
        let index =
            serde_json::json!({"weight_map": {"a": "model-00001-of-00002.safetensors", "b": "../../etc/hostname"}});
        std::fs::write(d.path().join("model.safetensors.index.json"), index.to_string()).unwrap();
        let e = Weights::open(d.path()).unwrap_err().to_string();
        assert!(e.contains("model.safetensors.index.json") && e.contains("shard '../../etc/hostname'"), "{e}");
        assert!(is_plain_file_name("model-00001-of-00002.safetensors"));
        for bad in ["/etc/hostname", "sub/x.safetensors", "..", ""] {
            assert!(!is_plain_file_name(bad), "{bad}");
        }
    }

    #[test]
    fn both_key_spellings_shapes_and_unused() {
        let d = std::env::temp_dir().join(format!("maxv1-weights-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let a: Vec<u8> = [1.0f32, 2.0, 3.0, 4.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        // bf16 1.5 = 0x3FC0.
        let b: Vec<u8> = [0x3FC0u16, 0x3FC0].iter().flat_map(|v| v.to_le_bytes()).collect();
        let mut t = HashMap::new();
        t.insert("model.visual.blocks.0.norm1.weight".to_string(), TensorView::new(Dtype::F32, vec![4], &a).unwrap());
        t.insert("model.language_model.norm.weight".to_string(), TensorView::new(Dtype::BF16, vec![2], &b).unwrap());
        t.insert("lm_head.weight".to_string(), TensorView::new(Dtype::F32, vec![2, 2], &a).unwrap());
        safetensors::serialize_to_file(t, None, &d.join("model.safetensors")).unwrap();
        let device = Device::flex();
        let mut w = Weights::open(&d).unwrap();
        let v: Vec<f32> =
            w.take("visual.blocks.0.norm1.weight", [4], &device).unwrap().into_data().try_to_vec().unwrap();
        assert_eq!(v, vec![1.0, 2.0, 3.0, 4.0]);
        let n: Vec<f32> = w.take("model.norm.weight", [2], &device).unwrap().into_data().try_to_vec().unwrap();
        assert_eq!(n, vec![1.5, 1.5]);
        let file = d.join("model.safetensors");
        match w.take::<1>("lm_head.weight", [4], &device).unwrap_err() {
            ModelError::ShapeMismatch { key, file: f, found, expected } => {
                assert_eq!((key.as_str(), f, found, expected), ("lm_head.weight", file.clone(), vec![2, 2], vec![4]));
            }
            other => panic!("{other}"),
        }
        let e = w.take::<1>("model.embed_tokens.weight", [4], &device).unwrap_err();
        assert!(
            matches!(&e, ModelError::MissingTensor { key, origin, expected: Some(s) }
                if key == "model.embed_tokens.weight" && *origin == file && s == &[4]),
            "{e:?}"
        );
        let e = e.to_string();
        assert!(e.contains("model.safetensors: no tensor 'model.embed_tokens.weight' (expected shape [4])"), "{e}");
        assert_eq!(w.unused(""), vec!["lm_head.weight".to_string()]);
        let e = w.take::<1>("model.norm.weight", [2], &device).unwrap_err();
        assert!(matches!(&e, ModelError::BadTensor { key, .. } if key == "model.norm.weight"), "{e:?}");
        assert!(e.to_string().contains("tensor 'model.norm.weight' taken twice"), "{e}");
        // A stored head beside tied embeddings is skipped, and said; untied, it would be an
        // extra tensor.
        assert_eq!(w.check_unused(&d, true).unwrap(), vec!["lm_head.weight".to_string()]);
        let e = w.check_unused(&d, false).unwrap_err().to_string();
        assert!(e.contains("1 checkpoint tensor(s)") && e.contains("'lm_head.weight'"), "{e}");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn tiled_transpose_matches_the_definition_at_ragged_sizes() {
        for (r, c) in [(1, 1), (1, 70), (31, 33), (32, 32), (64, 5), (70, 97), (40, 300), (3, 513), (0, 4)] {
            let v: Vec<f32> = (0..r * c).map(|i| i as f32).collect();
            let t = transpose(&v, r, c);
            assert_eq!(t.len(), r * c);
            for i in 0..r {
                for j in 0..c {
                    assert_eq!(t[j * r + i], v[i * c + j], "{r}x{c} at ({i}, {j})");
                }
            }
        }
        let ramp: Vec<u32> = (0..CHUNK as u32 + 3).collect();
        let straight = convert(&ramp, None, |i| i as f32);
        assert!(straight.iter().enumerate().all(|(i, &x)| x == i as f32));
    }

    #[test]
    fn tensor_bytes_are_read_in_place_when_aligned_and_copied_when_not() {
        let values: Vec<u16> = (0..9).map(|i| 0x3F80 + i).collect();
        let aligned: &[u8] = bytemuck::cast_slice(&values);
        assert!(matches!(words::<u16>(aligned), std::borrow::Cow::Borrowed(w) if w == values.as_slice()));
        // The same bytes one past a u16 boundary.
        let mut buffer = vec![0u16; values.len() + 1];
        let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut buffer);
        bytes[1..1 + aligned.len()].copy_from_slice(aligned);
        let odd = &bytes[1..1 + aligned.len()];
        assert!(matches!(words::<u16>(odd), std::borrow::Cow::Owned(w) if w == values));
    }

    #[test]
    fn tensors_beyond_the_architecture_are_refused_by_name() {
        let d = tempfile::tempdir().unwrap();
        let a: Vec<u8> = [1.0f32, 2.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        let mut t = HashMap::new();
        for k in ["model.norm.weight", "model.mtp_layers.0.norm.weight", "lm_head.weight"] {
            t.insert(k.to_string(), TensorView::new(Dtype::F32, vec![2], &a).unwrap());
        }
        safetensors::serialize_to_file(t, None, &d.path().join("model.safetensors")).unwrap();
        let mut w = Weights::open(d.path()).unwrap();
        w.take::<1>("model.norm.weight", [2], &Device::flex()).unwrap();
        let e = w.check_unused(d.path(), true).unwrap_err();
        assert!(
            matches!(&e, ModelError::UnusedTensors { keys, .. } if keys == &["model.mtp_layers.0.norm.weight"]),
            "{e}"
        );
        let e = e.to_string();
        assert!(e.contains("1 checkpoint tensor(s)") && e.contains("'model.mtp_layers.0.norm.weight'"), "{e}");
        assert!(e.contains(&d.path().display().to_string()), "{e}");
    }
}
