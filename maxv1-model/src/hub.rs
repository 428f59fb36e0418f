//! Where a `--model` comes from: a local folder, the `tiny` preset, or a hub id
//! (`org/name[@revision]`) found in the HuggingFace cache the way `huggingface_hub` finds it
//! (`huggingface_hub/constants.py` and `file_download.py` @ 0.36): the cache folder is
//! `HF_HUB_CACHE`, else `HF_HOME/hub`, else `$XDG_CACHE_HOME/huggingface/hub`, else
//! `~/.cache/huggingface/hub`; a repo lives in `models--{org}--{name}/`, where `refs/<revision>`
//! names a commit and `snapshots/<commit>/` holds its files (links into `blobs/`).
//!
//! The cache is searched first. Only when the snapshot is not there, and `HF_HUB_OFFLINE` is not
//! set, are the files downloaded (with the `hf-hub` crate, `HF_TOKEN` and `HF_ENDPOINT`
//! honoured) into the same cache, where transformers finds them too.

use std::path::{Path, PathBuf};

use crate::error::{ModelError, Result};

/// What a `--model` argument names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelSource {
    /// The tiny preset, written from scratch.
    Tiny,
    /// A folder on this machine.
    Dir(PathBuf),
    /// A repo of the hub.
    Hub {
        /// `org/name`.
        id: String,
        /// A branch, tag or commit; `main` when not given.
        revision: String,
    },
}

impl ModelSource {
    /// Reads a `--model` argument: `tiny`; a path that exists (a local folder wins over a hub
    /// id of the same spelling, as in `from_pretrained`); `org/name[@revision]`; anything else
    /// is a folder (missing, it fails when opened, naming it).
    pub fn parse(s: &str) -> ModelSource {
        if s == "tiny" {
            return ModelSource::Tiny;
        }
        if Path::new(s).exists() {
            return ModelSource::Dir(s.into());
        }
        let (id, revision) = s.split_once('@').unwrap_or((s, "main"));
        let part_ok = |p: &str| {
            !p.is_empty()
                && !p.starts_with('.')
                && p.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
                && !p.contains("..")
        };
        match id.split_once('/') {
            Some((org, name)) if part_ok(org) && part_ok(name) && !revision.is_empty() => {
                ModelSource::Hub { id: id.to_string(), revision: revision.to_string() }
            }
            _ => ModelSource::Dir(s.into()),
        }
    }
}

impl std::fmt::Display for ModelSource {
    /// The argument that [`ModelSource::parse`] reads back: `tiny`, the folder, `org/name` (with
    /// `@revision` unless it is `main`).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ModelSource::Tiny => f.write_str("tiny"),
            ModelSource::Dir(d) => write!(f, "{}", d.display()),
            ModelSource::Hub { id, revision } if revision == "main" => f.write_str(id),
            ModelSource::Hub { id, revision } => write!(f, "{id}@{revision}"),
        }
    }
}

/// Written as its argument string, so a configuration file says `model = "tiny"` or
/// `model = "Qwen/Qwen2.5-VL-3B-Instruct"`.
impl serde::Serialize for ModelSource {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for ModelSource {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        if s.trim().is_empty() {
            return Err(serde::de::Error::custom("an empty model: name a folder, a hub id or tiny"));
        }
        Ok(ModelSource::parse(&s))
    }
}

/// The hub settings of this process, from the environment (tests build their own).
#[derive(Debug, Clone)]
pub struct HubEnv {
    /// The cache folder holding `models--*`.
    pub cache: PathBuf,
    /// `HF_HUB_OFFLINE`: never download.
    pub offline: bool,
    /// `HF_ENDPOINT` (default: the public hub).
    pub endpoint: Option<String>,
    /// `HF_TOKEN`, for gated or private repos.
    pub token: Option<String>,
}

impl HubEnv {
    /// Reads `HF_HUB_CACHE`, `HF_HOME`, `XDG_CACHE_HOME`, `HOME`, `HF_HUB_OFFLINE`,
    /// `HF_ENDPOINT` and `HF_TOKEN`.
    pub fn from_env() -> HubEnv {
        let var = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
        let cache =
            var("HF_HUB_CACHE").or_else(|| var("HUGGINGFACE_HUB_CACHE")).map(PathBuf::from).unwrap_or_else(|| {
                let home = var("HF_HOME").map(PathBuf::from).unwrap_or_else(|| {
                    var("XDG_CACHE_HOME")
                        .map(PathBuf::from)
                        .unwrap_or_else(|| PathBuf::from(var("HOME").unwrap_or_else(|| ".".into())).join(".cache"))
                        .join("huggingface")
                });
                home.join("hub")
            });
        // huggingface_hub's truthy values.
        let offline = var("HF_HUB_OFFLINE")
            .is_some_and(|v| matches!(v.to_ascii_lowercase().as_str(), "1" | "on" | "yes" | "true"));
        HubEnv { cache, offline, endpoint: var("HF_ENDPOINT"), token: var("HF_TOKEN") }
    }

    /// The snapshot folder of `id` at `revision` in the cache, if it is there: `refs/<revision>`
    /// names the commit, or `revision` is the commit itself.
    pub fn cached(&self, id: &str, revision: &str) -> Option<PathBuf> {
        let repo = self.cache.join(format!("models--{}", id.replace('/', "--")));
        let commit = std::fs::read_to_string(repo.join("refs").join(revision))
            .map(|c| c.trim().to_string())
            .unwrap_or_else(|_| revision.to_string());
        if !is_commit(&commit) {
            return None;
        }
        let snapshot = repo.join("snapshots").join(commit);
        snapshot.join("config.json").is_file().then_some(snapshot)
    }

    /// The folder of a `--model` argument: `tiny` is the caller's to write (`None`), a folder is
    /// itself, a hub id its cached snapshot, downloaded first when missing and allowed.
    pub fn resolve(&self, source: &ModelSource) -> Result<Option<PathBuf>> {
        match source {
            ModelSource::Tiny => Ok(None),
            ModelSource::Dir(d) => Ok(Some(d.clone())),
            ModelSource::Hub { id, revision } => {
                if let Some(s) = self.cached(id, revision) {
                    return Ok(Some(s));
                }
                if self.offline {
                    return Err(ModelError::Hub {
                        id: id.clone(),
                        revision: revision.clone(),
                        reason: format!(
                            "not in the cache {} and HF_HUB_OFFLINE is set: download it there (huggingface-cli download {id}), unset HF_HUB_OFFLINE, or pass a local folder",
                            self.cache.display()
                        ),
                    });
                }
                self.download(id, revision).map(Some)
            }
        }
    }

    /// Downloads the files a checkpoint folder needs into the cache; returns the snapshot.
    fn download(&self, id: &str, revision: &str) -> Result<PathBuf> {
        let fail = |reason: String| ModelError::Hub { id: id.to_string(), revision: revision.to_string(), reason };
        let mut builder = hf_hub::api::sync::ApiBuilder::new().with_cache_dir(self.cache.clone()).with_progress(true);
        if let Some(e) = &self.endpoint {
            builder = builder.with_endpoint(e.clone());
        }
        if self.token.is_some() {
            builder = builder.with_token(self.token.clone());
        }
        let api = builder.build().map_err(|e| fail(format!("setting up the download: {e}")))?;
        let repo = api.repo(hf_hub::Repo::with_revision(id.to_string(), hf_hub::RepoType::Model, revision.to_string()));
        let offline_hint = "(no network? set HF_HUB_OFFLINE=1 to use only the cache, or pass a local folder)";
        let info = repo.info().map_err(|e| fail(format!("listing its files: {e} {offline_hint}")))?;
        let wanted: Vec<&str> =
            info.siblings.iter().map(|s| s.rfilename.as_str()).filter(|f| is_checkpoint_file(f)).collect();
        if !wanted.contains(&"config.json") {
            return Err(fail("the repo has no config.json: not a model checkpoint".into()));
        }
        let mut snapshot = None;
        for f in wanted {
            let path = repo.get(f).map_err(|e| fail(format!("downloading {f}: {e} {offline_hint}")))?;
            snapshot = path.parent().map(Path::to_path_buf);
        }
        snapshot.ok_or_else(|| fail("nothing was downloaded".into()))
    }
}

/// The files of a hub repo a checkpoint folder needs (weights, configuration, tokenizer, chat
/// template); READMEs, images, other formats' weights are left on the hub.
fn is_checkpoint_file(name: &str) -> bool {
    !name.contains('/')
        && (name.ends_with(".safetensors")
            || matches!(
                name,
                "config.json"
                    | "model.safetensors.index.json"
                    | "tokenizer.json"
                    | "tokenizer_config.json"
                    | "chat_template.json"
                    | "chat_template.jinja"
                    | "preprocessor_config.json"
                    | "generation_config.json"
                    | "special_tokens_map.json"
            ))
}

/// A 40-digit hex commit hash.
fn is_commit(s: &str) -> bool {
    s.len() == 40 && s.bytes().all(|b| b.is_ascii_hexdigit())
}

#[cfg(test)]
mod tests {
    use super::*;

    const COMMIT: &str = "66285546d2b821cf421d4f5eb2576359d3770cd3";

    /// A cache as huggingface_hub lays it out: blobs, a snapshot of links into them, a ref.
    fn fake_cache(root: &Path) -> PathBuf {
        let repo = root.join("models--Qwen--Qwen2.5-VL-3B-Instruct");
        let snapshot = repo.join("snapshots").join(COMMIT);
        std::fs::create_dir_all(repo.join("blobs")).unwrap();
        std::fs::create_dir_all(&snapshot).unwrap();
        std::fs::create_dir_all(repo.join("refs")).unwrap();
        std::fs::write(repo.join("blobs/0a1b2c"), "{\"model_type\": \"qwen2_5_vl\"}").unwrap();
        #[cfg(unix)]
        std::os::unix::fs::symlink("../../blobs/0a1b2c", snapshot.join("config.json")).unwrap();
        #[cfg(not(unix))]
        std::fs::copy(repo.join("blobs/0a1b2c"), snapshot.join("config.json")).unwrap();
        std::fs::write(repo.join("refs/main"), COMMIT).unwrap();
        snapshot
    }

    fn env(cache: &Path, offline: bool) -> HubEnv {
        // A closed port on this machine: a download attempt fails at once, touching no network.
        HubEnv { cache: cache.to_path_buf(), offline, endpoint: Some("http://127.0.0.1:9".into()), token: None }
    }

    #[test]
    fn model_arguments_are_read_as_huggingface_does() {
        assert_eq!(ModelSource::parse("tiny"), ModelSource::Tiny);
        let hub = |id: &str, rev: &str| ModelSource::Hub { id: id.into(), revision: rev.into() };
        assert_eq!(ModelSource::parse("Qwen/Qwen2.5-VL-3B-Instruct"), hub("Qwen/Qwen2.5-VL-3B-Instruct", "main"));
        assert_eq!(ModelSource::parse("XiaomiMiMo/MiMo-VL-7B-RL@v1.0"), hub("XiaomiMiMo/MiMo-VL-7B-RL", "v1.0"));
        for dir in ["/models/qwen", "./runs/a", "../x/y", "a/b/c", "runs/qwen3b/best/"] {
            assert!(matches!(ModelSource::parse(dir), ModelSource::Dir(_)), "{dir}");
        }
        // An existing folder wins over the hub id it looks like.
        let d = tempfile::tempdir().unwrap();
        let local = d.path().join("org").join("name");
        std::fs::create_dir_all(&local).unwrap();
        let s = local.to_str().unwrap();
        assert_eq!(ModelSource::parse(s), ModelSource::Dir(s.into()));
    }

    #[test]
    fn a_model_source_is_written_as_the_argument_it_was_read_from() {
        for arg in ["tiny", "Qwen/Qwen2.5-VL-3B-Instruct", "XiaomiMiMo/MiMo-VL-7B-RL@v1.0", "/models/qwen"] {
            let m = ModelSource::parse(arg);
            assert_eq!(m.to_string(), arg);
            let json = serde_json::to_string(&m).unwrap();
            assert_eq!(json, format!("\"{arg}\""));
            assert_eq!(serde_json::from_str::<ModelSource>(&json).unwrap(), m);
        }
        assert_eq!(ModelSource::parse("org/name@main").to_string(), "org/name");
        let e = serde_json::from_str::<ModelSource>("\" \"").unwrap_err().to_string();
        assert!(e.contains("empty model"), "{e}");
    }

    #[test]
    fn a_cached_snapshot_is_found_by_ref_or_commit_without_network() {
        let d = tempfile::tempdir().unwrap();
        let snapshot = fake_cache(d.path());
        let e = env(d.path(), false);
        let src = ModelSource::parse("Qwen/Qwen2.5-VL-3B-Instruct");
        let dir = e.resolve(&src).unwrap().unwrap();
        assert_eq!(dir, snapshot);
        assert!(std::fs::read_to_string(dir.join("config.json")).unwrap().contains("qwen2_5_vl"));
        let by_commit = ModelSource::parse(&format!("Qwen/Qwen2.5-VL-3B-Instruct@{COMMIT}"));
        assert_eq!(e.resolve(&by_commit).unwrap().unwrap(), snapshot);
    }

    #[test]
    fn missing_from_the_cache_offline_or_unreachable_is_a_clear_error() {
        let d = tempfile::tempdir().unwrap();
        fake_cache(d.path());
        let missing = ModelSource::parse("Qwen/Qwen2.5-VL-7B-Instruct");
        let e = env(d.path(), true).resolve(&missing).unwrap_err().to_string();
        assert!(
            e.contains("Qwen/Qwen2.5-VL-7B-Instruct")
                && e.contains("HF_HUB_OFFLINE")
                && e.contains(&d.path().display().to_string()),
            "{e}"
        );
        let wrong_rev = ModelSource::parse("Qwen/Qwen2.5-VL-3B-Instruct@v9");
        assert!(env(d.path(), true).resolve(&wrong_rev).unwrap_err().to_string().contains("@v9"));
        // Not offline: the download is tried, and its failure says what to do.
        let e = env(d.path(), false).resolve(&missing).unwrap_err().to_string();
        assert!(
            e.contains("Qwen/Qwen2.5-VL-7B-Instruct")
                && e.contains("listing its files")
                && e.contains("HF_HUB_OFFLINE=1"),
            "{e}"
        );
    }

    #[test]
    fn only_checkpoint_files_are_fetched() {
        for f in ["config.json", "model-00001-of-00002.safetensors", "chat_template.json", "tokenizer.json"] {
            assert!(is_checkpoint_file(f), "{f}");
        }
        for f in ["README.md", "pytorch_model.bin", "onnx/model.safetensors", "figures/a.png"] {
            assert!(!is_checkpoint_file(f), "{f}");
        }
    }
}
