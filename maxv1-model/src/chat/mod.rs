//! Tokenizer and prompt: the checkpoint's `tokenizer.json` through the `tokenizers` crate, its
//! chat template (found where transformers looks, see [`find_template`]) rendered with
//! minijinja under a bound on instructions and on memory ([`memory`]), `<|image_pad|>`
//! expansion, and the waypoint placeholder token.

use std::path::Path;
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use tokenizers::{AddedToken, Tokenizer};

use crate::error::{ModelError, Result};

pub mod memory;

/// The Qwen2.5-VL chat template (the hub's), used when the checkpoint ships none.
pub const QWEN2_5_VL_TEMPLATE: &str = concat!(
    "{% set image_count = namespace(value=0) %}{% set video_count = namespace(value=0) %}{% for message in messages %}",
    "{% if loop.first and message['role'] != 'system' %}<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}",
    "<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}{{ message['content'] }}<|im_end|>\n",
    "{% else %}{% for content in message['content'] %}{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}",
    "{% set image_count.value = image_count.value + 1 %}{% if add_vision_id %}Picture {{ image_count.value }}: {% endif %}",
    "<|vision_start|><|image_pad|><|vision_end|>{% elif content['type'] == 'video' or 'video' in content %}",
    "{% set video_count.value = video_count.value + 1 %}{% if add_vision_id %}Video {{ video_count.value }}: {% endif %}",
    "<|vision_start|><|video_pad|><|vision_end|>{% elif 'text' in content %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n",
    "{% endif %}{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
);

/// The image placeholder the processor expands.
pub const IMAGE_PAD: &str = "<|image_pad|>";
/// Max-V1's waypoint placeholder.
pub const WAYPOINT_TOKEN: &str = "<|waypoint|>";

/// One part of a message.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "type", rename_all = "lowercase")]
pub enum Part {
    /// An image (its pixels travel separately).
    Image,
    /// Text.
    Text {
        /// The text.
        text: String,
    },
}

/// Message content: a plain string or a list of parts, as in transformers.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum Content {
    /// Plain text.
    Text(String),
    /// Images and text in order.
    Parts(Vec<Part>),
}

/// One chat message.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Message {
    /// `system`, `user` or `assistant`.
    pub role: String,
    /// Its content.
    pub content: Content,
}

/// Where the camera image stands in the user turn. The paper gives the prompt's text, not its
/// order with the image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImagePosition {
    /// The image, then the text: the order of Qwen2.5-VL's own examples (its model card's
    /// and transformers'), for the pre-trained checkpoints.
    #[default]
    BeforeText,
    /// The text, then the image, just before the answer. The waypoint tokens then stand a fixed
    /// number of positions after each image token, whatever the scene description's length, so
    /// the decoder's rotary angles tell a model learning from scratch which image column a token
    /// comes from (docs/synthetic-world.md, "Where the image stands in the prompt").
    AfterText,
}

impl std::str::FromStr for ImagePosition {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "before_text" => Ok(ImagePosition::BeforeText),
            "after_text" => Ok(ImagePosition::AfterText),
            o => Err(format!("unknown image position '{o}' (before_text | after_text)")),
        }
    }
}

impl Message {
    /// The Max-V1 user turn: the image first, then the prompt text.
    pub fn user_with_image(text: impl Into<String>) -> Message {
        Message::user_turn(text, ImagePosition::BeforeText)
    }

    /// The Max-V1 user turn with the image `at` its place.
    pub fn user_turn(text: impl Into<String>, at: ImagePosition) -> Message {
        let (image, text) = (Part::Image, Part::Text { text: text.into() });
        let parts = match at {
            ImagePosition::BeforeText => vec![image, text],
            ImagePosition::AfterText => vec![text, image],
        };
        Message { role: "user".into(), content: Content::Parts(parts) }
    }
}

/// A checkpoint's tokenizer and chat template.
pub struct ChatTokenizer {
    /// The tokenizer.
    pub tokenizer: Tokenizer,
    /// The chat template source, as read.
    pub template: String,
    /// The same, compiled once (rendering runs for every training sample).
    compiled: ChatTemplate,
}

/// Instructions one rendering may execute: the Qwen2.5-VL template takes about a hundred per
/// message, so this is room for conversations far longer than a driving prompt, while a
/// template that loops without end stops in well under a second.
pub const CHAT_TEMPLATE_FUEL: u64 = 1_000_000;

/// A compiled chat template, rendered as transformers' `apply_chat_template(..., tokenize=False)`.
pub struct ChatTemplate {
    /// Where it came from (a file, a file and key, or the built-in one), for errors.
    pub source: String,
    env: Arc<minijinja::Environment<'static>>,
    memory_limit: usize,
}

impl ChatTemplate {
    /// Compiles `text`; `source` names it in errors. Compiling and every rendering may hold
    /// [`memory::CHAT_TEMPLATE_MEMORY`] bytes.
    pub fn compile(text: String, source: String) -> Result<ChatTemplate> {
        Self::compile_with_limit(text, source, memory::CHAT_TEMPLATE_MEMORY)
    }

    /// As [`ChatTemplate::compile`], with another bound on the bytes compiling and one
    /// rendering may hold. Compiling is bounded too: minijinja folds constant expressions
    /// (`'x' * 99999999`) when it compiles.
    pub fn compile_with_limit(text: String, source: String, memory_limit: usize) -> Result<ChatTemplate> {
        let compiled = memory::bounded(memory_limit, move || {
            let mut env = minijinja::Environment::new();
            // Templates are written for Python's jinja2: keep trailing newlines, no auto-escaping.
            env.set_keep_trailing_newline(true);
            env.set_fuel(Some(CHAT_TEMPLATE_FUEL));
            // Hub templates call Python's str methods (`.strip()`, `.startswith()`, `.split()`
            // ...) and transformers' `raise_exception`.
            env.set_unknown_method_callback(minijinja_contrib::pycompat::unknown_method_callback);
            env.add_function("raise_exception", |message: String| -> std::result::Result<String, minijinja::Error> {
                Err(minijinja::Error::new(minijinja::ErrorKind::InvalidOperation, message))
            });
            env.add_template_owned("chat", text).map(|()| env)
        });
        let env = match compiled {
            Ok(Ok(env)) => env,
            Ok(Err(e)) => return Err(ModelError::Template { origin: source, reason: e.to_string() }),
            Err(stopped) => return Err(ModelError::Template { origin: source, reason: stopped.why(memory_limit) }),
        };
        Ok(ChatTemplate { source, env: Arc::new(env), memory_limit })
    }

    /// The conversation rendered, with the assistant prompt appended when
    /// `add_generation_prompt`. A template that runs out of [`CHAT_TEMPLATE_FUEL`], or holds
    /// more than its memory limit (where [`memory::TemplateMemoryLimit`] is the global
    /// allocator), is an error.
    pub fn render(&self, messages: &[Message], add_generation_prompt: bool) -> Result<String> {
        let ctx = minijinja::context! {
            messages => minijinja::Value::from_serialize(messages),
            add_generation_prompt => add_generation_prompt,
            add_vision_id => false,
        };
        let env = Arc::clone(&self.env);
        let rendered = memory::bounded(self.memory_limit, move || env.get_template("chat").and_then(|t| t.render(ctx)));
        let why = match rendered {
            Ok(Ok(text)) => return Ok(text),
            Ok(Err(e)) if e.kind() == minijinja::ErrorKind::OutOfFuel => {
                format!("stopped after {CHAT_TEMPLATE_FUEL} instructions (a loop without end?)")
            }
            Ok(Err(e)) => e.to_string(),
            Err(stopped) => stopped.why(self.memory_limit),
        };
        Err(ModelError::Template { origin: self.source.clone(), reason: why })
    }
}

impl std::fmt::Debug for ChatTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ChatTokenizer").field("vocab_with_added", &self.tokenizer.get_vocab_size(true)).finish()
    }
}

fn bad(path: &Path, reason: impl Into<String>) -> ModelError {
    ModelError::BadConfig { path: path.to_path_buf(), reason: reason.into() }
}

/// The checkpoint's chat template and where it was found, in the order transformers reads a
/// processor's (`processing_utils.py` @ 4.5x: `chat_template.jinja`, then the legacy
/// `chat_template.json`), then the tokenizer's `tokenizer_config.json` `chat_template` (a string,
/// or a list of named templates of which `default` is taken); a folder with none gets the
/// built-in Qwen2.5-VL template, and its source says so.
pub fn find_template(dir: &Path) -> Result<(String, String)> {
    let read = |p: &Path| std::fs::read_to_string(p).map_err(|e| bad(p, e.to_string()));
    let json =
        |p: &Path| -> Result<serde_json::Value> { serde_json::from_str(&read(p)?).map_err(|e| bad(p, e.to_string())) };
    let jinja = dir.join("chat_template.jinja");
    if jinja.is_file() {
        return Ok((read(&jinja)?, jinja.display().to_string()));
    }
    let legacy = dir.join("chat_template.json");
    if legacy.is_file() {
        let t = json(&legacy)?;
        let t =
            t.get("chat_template").and_then(|t| t.as_str()).ok_or_else(|| bad(&legacy, "no 'chat_template' string"))?;
        return Ok((t.to_string(), format!("{} (chat_template)", legacy.display())));
    }
    let cfg = dir.join("tokenizer_config.json");
    if cfg.is_file() {
        match json(&cfg)?.get("chat_template") {
            Some(serde_json::Value::String(t)) => return Ok((t.clone(), format!("{} (chat_template)", cfg.display()))),
            Some(serde_json::Value::Array(named)) => {
                let default = named.iter().find(|t| t.get("name").and_then(|n| n.as_str()) == Some("default"));
                let t = default
                    .and_then(|t| t.get("template"))
                    .and_then(|t| t.as_str())
                    .ok_or_else(|| bad(&cfg, "'chat_template' is a list of named templates without a 'default' one"))?;
                return Ok((t.to_string(), format!("{} (chat_template 'default')", cfg.display())));
            }
            Some(_) => return Err(bad(&cfg, "'chat_template' is neither a string nor a list of named templates")),
            None => {}
        }
    }
    Ok((QWEN2_5_VL_TEMPLATE.to_string(), format!("the built-in Qwen2.5-VL template ({} has none)", dir.display())))
}

impl ChatTokenizer {
    /// Loads `dir/tokenizer.json` and the chat template of `dir`.
    pub fn from_dir(dir: &Path) -> Result<ChatTokenizer> {
        let tok_path = dir.join("tokenizer.json");
        let tokenizer = Tokenizer::from_file(&tok_path).map_err(|e| bad(&tok_path, e.to_string()))?;
        let (template, template_source) = find_template(dir)?;
        let compiled = ChatTemplate::compile(template.clone(), template_source)?;
        Ok(ChatTokenizer { tokenizer, template, compiled })
    }

    /// Where the chat template came from: its file (and key), or the built-in Qwen2.5-VL one.
    pub fn template_source(&self) -> &str {
        &self.compiled.source
    }

    /// The conversation rendered by the chat template (as `apply_chat_template(...,
    /// tokenize=False)`), with the assistant prompt appended when `add_generation_prompt`.
    pub fn render(&self, messages: &[Message], add_generation_prompt: bool) -> Result<String> {
        self.compiled.render(messages, add_generation_prompt)
    }

    /// The first added special token (`<|image_pad|>`, `<|im_end|>`, the waypoint token ...)
    /// written out inside `text`. Text from a record must not hold one: the tokenizer would read
    /// it as that token, not as characters, and break the sample's layout.
    pub fn special_token_in(&self, text: &str) -> Option<String> {
        // Borrowed, not `get_added_tokens_decoder()`'s copy: this runs for every prompt.
        let decoder = self.tokenizer.get_added_vocabulary().get_added_tokens_decoder();
        let mut specials: Vec<&str> =
            decoder.values().filter(|t| t.special && !t.content.is_empty()).map(|t| t.content.as_str()).collect();
        specials.sort_unstable();
        specials.into_iter().find(|s| text.contains(s)).map(String::from)
    }

    /// Replaces the i-th `<|image_pad|>` with `merged_tokens[i]` copies (the processor's expansion).
    pub fn expand_image_pads(text: &str, merged_tokens: &[usize]) -> Result<String> {
        let parts: Vec<&str> = text.split(IMAGE_PAD).collect();
        if parts.len() - 1 != merged_tokens.len() {
            return Err(ModelError::PromptImages(format!(
                "the prompt has {} image placeholders but {} images were given",
                parts.len() - 1,
                merged_tokens.len()
            )));
        }
        let mut out = String::with_capacity(text.len() + merged_tokens.iter().sum::<usize>() * IMAGE_PAD.len());
        for (i, p) in parts.iter().enumerate() {
            out.push_str(p);
            if let Some(&n) = merged_tokens.get(i) {
                out.push_str(&IMAGE_PAD.repeat(n));
            }
        }
        Ok(out)
    }

    /// Token ids of `text` (no special tokens added: the template holds them).
    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        self.tokenizer
            .encode(text, false)
            .map(|e| e.get_ids().to_vec())
            .map_err(|e| ModelError::Tokenizer(e.to_string()))
    }

    /// The id of a token string, if it is in the vocabulary.
    pub fn token_id(&self, token: &str) -> Option<u32> {
        self.tokenizer.token_to_id(token)
    }

    /// Adds the waypoint placeholder as a special token (not normalised) and returns its id:
    /// `len(tokenizer)` for a new token, as transformers' `add_tokens` gives. The embedding must
    /// already have that row (Qwen2.5-VL's has spare rows); never shrink it to the tokenizer.
    pub fn add_waypoint_token(&mut self) -> u32 {
        if let Some(id) = self.token_id(WAYPOINT_TOKEN) {
            return id;
        }
        self.tokenizer.add_special_tokens(&[AddedToken::from(WAYPOINT_TOKEN, true).normalized(false)]);
        self.token_id(WAYPOINT_TOKEN).expect("the token was just added")
    }
}
