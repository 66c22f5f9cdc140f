//! The VLM annotator: a blocking client of an OpenAI-compatible chat-completions API (vLLM,
//! Ollama, llama.cpp server, ...) that asks a vision-language model the paper's ranking question
//! (section III-C) about two grid images and maps its answer onto the sign convention of
//! [`Preference`](crate::Preference).
//!
//! **Request.** `POST {endpoint}/v1/chat/completions` (the endpoint may end in `/v1`, or be
//! the full `.../chat/completions` URL) with `model`, `temperature: 0`, optionally
//! `max_tokens` and `response_format: {"type": "json_object"}`, and two messages: a system
//! message, and a user message whose content is a list of parts: the task description and the
//! numbered relationships ([`task_prompt`]), `"First sequence:"`, the first window's grid as
//! `image_url` (`data:image/png;base64,...`), `"Second sequence:"`, the second grid, and the
//! question with the answer format ([`question_prompt`]). An API key, when given, is sent as
//! `Authorization: Bearer`.
//!
//! **Answer.** The assistant message content must hold one JSON object
//! `{"importance": {"<relationship>": "first"|"second"|"equal", ...}, "progress":
//! "first"|"second"|"equal"}` ([`parse_answer`]; code fences, `<think>` blocks and text around
//! the object are tolerated). `"first"` names the first sequence: for importance, the one in
//! which the relationship matters more (label -1); for progress, the one that shows *further*
//! progress, that is the later one (label -1, since +1 means window 0 is earlier); `"second"`
//! gives +1 and `"equal"` 0 in both ([`Choice`]).
//!
//! **Failures.** Connection errors, timeouts, HTTP 429 and 5xx, and answers that do not parse
//! are retried up to `retries` times, waiting `backoff`, `2 backoff`, `4 backoff`, ... (at most
//! 30 s) in between; other HTTP errors (a wrong path, an unknown model) fail at once with the
//! server's message. After the last attempt the error quotes the (truncated) reply.
//!
//! **Cache.** With a cache directory, every answer that parsed is stored in
//! `<dir>/<key>.json`, where the key is the FNV-1a 64 hash ([`fnv1a64`]) of the complete
//! request body (model, prompt, both images, settings); a later identical request reads it
//! instead of calling the server, so an interrupted run resumes where it stopped and a rerun
//! costs nothing. The file also records the body's length, checked on reading.

use std::fs;
use std::path::{Path, PathBuf};
use std::time::Duration;

use base64::Engine;
use firmware_like_runtime::tables::TaskTable;
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// Settings of the VLM client; the defaults (besides `endpoint` and `model`) are those of
/// `rafail annotate`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct VlmConfig {
    /// Base URL of the server, e.g. `http://localhost:8000` (vLLM), `http://localhost:11434`
    /// (Ollama) or `http://localhost:8080` (llama.cpp); with or without the trailing `/v1`.
    pub endpoint: String,
    /// Model name as the server knows it.
    pub model: String,
    /// Bearer token, when the server wants one.
    pub api_key: Option<String>,
    /// Limit for one HTTP exchange, connection to last byte (default 120 s).
    pub timeout: Duration,
    /// Attempts after the first one (default 3).
    pub retries: u32,
    /// Wait before the first retry, doubled for each further one (default 1 s).
    pub backoff: Duration,
    /// Cache directory (module docs); `None` disables the cache.
    pub cache_dir: Option<PathBuf>,
    /// Send `response_format: {"type": "json_object"}` (default true; some servers reject it).
    pub json_mode: bool,
    /// `max_tokens` of the request; `None` leaves the server's default (needed by reasoning
    /// models that think before answering).
    pub max_tokens: Option<u32>,
}

impl VlmConfig {
    /// The settings with the defaults for everything but the server and the model.
    pub fn new(endpoint: impl Into<String>, model: impl Into<String>) -> Self {
        VlmConfig {
            endpoint: endpoint.into(),
            model: model.into(),
            api_key: None,
            timeout: Duration::from_secs(120),
            retries: 3,
            backoff: Duration::from_secs(1),
            cache_dir: None,
            json_mode: true,
            max_tokens: None,
        }
    }
}

/// One answer of the VLM to one question: which sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Choice {
    /// The first sequence (window 0).
    First,
    /// The second sequence (window 1).
    Second,
    /// Neither: equal importance, or the same progress.
    Equal,
}

impl Choice {
    /// Reads `"first"`, `"second"` or `"equal"` (case and surrounding blanks ignored; also
    /// `"same"`, `"tie"`, `"both"`, `"neither"` for equal, and `"first sequence"` style
    /// phrases).
    pub fn parse(text: &str) -> Option<Choice> {
        let text = text.trim().to_ascii_lowercase();
        let word = text
            .split(|c: char| !c.is_ascii_alphanumeric())
            .find(|w| !w.is_empty())?;
        match word {
            "first" => Some(Choice::First),
            "second" => Some(Choice::Second),
            "equal" | "equally" | "same" | "tie" | "both" | "neither" => Some(Choice::Equal),
            _ => None,
        }
    }

    /// The importance label: the relationship matters more in the first sequence -> -1, in
    /// the second -> +1, equally -> 0.
    pub fn importance_label(self) -> i8 {
        match self {
            Choice::First => -1,
            Choice::Second => 1,
            Choice::Equal => 0,
        }
    }

    /// The progress label for "which sequence shows further task progress": the first ->
    /// window 0 is later -> -1; the second -> window 0 is earlier -> +1; the same -> 0.
    pub fn progress_label(self) -> i8 {
        match self {
            Choice::First => -1,
            Choice::Second => 1,
            Choice::Equal => 0,
        }
    }
}

/// The system message.
pub const SYSTEM_PROMPT: &str = "You are a careful annotator of robot manipulation videos. \
    You compare two short frame sequences of a task and answer with strict JSON only.";

/// The first text part: the task, how the images are laid out, and the numbered relationships.
pub fn task_prompt(table: &TaskTable) -> String {
    let mut text = format!(
        "Task: {}\n\n\
         You will see two images. Each shows 4 consecutive camera frames of a robot \
         demonstration of this task, arranged in a 2x2 grid and read left to right, top to \
         bottom (frame 1 top left, frame 4 bottom right). The two sequences come from random \
         moments of possibly different demonstrations.\n\n\
         Object relationships (pairs of task entities):\n",
        table.description.trim()
    );
    for (k, relationship) in table.relationships.iter().enumerate() {
        let a = &table.entities[usize::from(relationship.a)];
        let b = &table.entities[usize::from(relationship.b)];
        text.push_str(&format!(
            "{}. {}: the {} and the {}\n",
            k + 1,
            relationship.name,
            a.prompt,
            b.prompt
        ));
    }
    text
}

/// The last text part: the questions and the exact answer format.
pub fn question_prompt(table: &TaskTable) -> String {
    let example: Vec<String> = table
        .relationships
        .iter()
        .map(|r| format!("\"{}\": \"first\" or \"second\" or \"equal\"", r.name))
        .collect();
    format!(
        "Given the task description, rank the importance of every object relationship between \
         the two sequences: in which sequence does the relationship matter more for the task \
         at that stage (the state of that pair of objects decides whether what the robot is \
         doing or about to do succeeds)? Equal importance is allowed. Then decide which of the \
         two sequences shows further task progress, closer to the goal; the same progress is \
         allowed.\n\n\
         Answer with a single JSON object and nothing else, in exactly this form:\n\
         {{\"importance\": {{{}}}, \"progress\": \"first\" or \"second\" or \"equal\"}}\n\
         For importance, \"first\" means the relationship is more important in the first \
         sequence, \"second\" in the second sequence, \"equal\" equally important in both. \
         For progress, \"first\" means the first sequence shows further task progress, \
         \"second\" the second sequence, \"equal\" the same progress. Use every relationship \
         name exactly once.",
        example.join(", ")
    )
}

#[derive(Serialize)]
struct ChatRequest<'a> {
    model: &'a str,
    messages: [Message<'a>; 2],
    temperature: f32,
    #[serde(skip_serializing_if = "Option::is_none")]
    max_tokens: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    response_format: Option<ResponseFormat>,
}

#[derive(Serialize)]
struct ResponseFormat {
    #[serde(rename = "type")]
    kind: &'static str,
}

#[derive(Serialize)]
struct Message<'a> {
    role: &'static str,
    content: Content<'a>,
}

#[derive(Serialize)]
#[serde(untagged)]
enum Content<'a> {
    Text(&'a str),
    Parts(Vec<Part>),
}

#[derive(Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
enum Part {
    Text { text: String },
    ImageUrl { image_url: ImageUrl },
}

#[derive(Serialize)]
struct ImageUrl {
    url: String,
}

fn image_part(png: &[u8]) -> Part {
    Part::ImageUrl {
        image_url: ImageUrl {
            url: format!(
                "data:image/png;base64,{}",
                base64::engine::general_purpose::STANDARD.encode(png)
            ),
        },
    }
}

/// The JSON body of the request comparing the grids `png0` (first) and `png1` (second).
/// Deterministic: the same inputs give the same bytes (the cache key).
pub fn request_body(config: &VlmConfig, table: &TaskTable, png0: &[u8], png1: &[u8]) -> Vec<u8> {
    let text = |text: String| Part::Text { text };
    let request = ChatRequest {
        model: &config.model,
        messages: [
            Message {
                role: "system",
                content: Content::Text(SYSTEM_PROMPT),
            },
            Message {
                role: "user",
                content: Content::Parts(vec![
                    text(task_prompt(table)),
                    text("First sequence:".into()),
                    image_part(png0),
                    text("Second sequence:".into()),
                    image_part(png1),
                    text(question_prompt(table)),
                ]),
            },
        ],
        temperature: 0.0,
        max_tokens: config.max_tokens,
        response_format: config.json_mode.then_some(ResponseFormat {
            kind: "json_object",
        }),
    };
    serde_json::to_vec(&request).expect("a request serialises")
}

/// The chat-completions URL for `endpoint` (module docs).
pub fn chat_url(endpoint: &str) -> String {
    let base = endpoint.trim().trim_end_matches('/');
    if base.ends_with("/chat/completions") {
        base.to_string()
    } else if base.ends_with("/v1") {
        format!("{base}/chat/completions")
    } else {
        format!("{base}/v1/chat/completions")
    }
}

/// FNV-1a, 64 bits: the cache key of a request body.
pub use firmware_like_runtime::hash::fnv1a64;

/// The longest reply read (a comparison's answer is a few hundred bytes; a reasoning model's
/// `<think>` text a few tens of kilobytes): anything longer is refused, not searched.
pub const MAX_REPLY_LEN: usize = 1 << 20;
/// How many `{` positions [`extract_json_object`] tries as the start of an object: each try is
/// a scan to the object's end, so a reply of nothing but `{` would be quadratic without it.
const MAX_JSON_CANDIDATES: usize = 64;

/// The first JSON object in `text`: the whole text, else the inside of a ```` ``` ```` fence,
/// else the first balanced `{...}` that parses (preferring one with an `importance` key) among
/// the first [`MAX_JSON_CANDIDATES`]. A `<think>...</think>` prefix is skipped.
pub fn extract_json_object(text: &str) -> Option<serde_json::Map<String, Value>> {
    let text = match text.rfind("</think>") {
        Some(end) => &text[end + "</think>".len()..],
        None => text,
    };
    let as_object = |candidate: &str| match serde_json::from_str::<Value>(candidate.trim()) {
        Ok(Value::Object(map)) => Some(map),
        _ => None,
    };
    if let Some(map) = as_object(text) {
        return Some(map);
    }
    if let Some(open) = text.find("```") {
        let rest = &text[open + 3..];
        // Skip the info string (`json`) up to the end of the fence line.
        let body = rest.find('\n').map_or(rest, |nl| &rest[nl + 1..]);
        if let Some(close) = body.find("```")
            && let Some(map) = as_object(&body[..close])
        {
            return Some(map);
        }
    }
    let mut fallback = None;
    for (start, _) in text.match_indices('{').take(MAX_JSON_CANDIDATES) {
        let Some(end) = balanced_end(&text[start..]) else {
            continue;
        };
        if let Some(map) = as_object(&text[start..start + end]) {
            if map.contains_key("importance") {
                return Some(map);
            }
            fallback.get_or_insert(map);
        }
    }
    fallback
}

/// Length of the balanced `{...}` at the start of `text` (JSON strings respected).
fn balanced_end(text: &str) -> Option<usize> {
    let (mut depth, mut in_string, mut escaped) = (0usize, false, false);
    for (i, c) in text.char_indices() {
        if in_string {
            match (escaped, c) {
                (true, _) => escaped = false,
                (false, '\\') => escaped = true,
                (false, '"') => in_string = false,
                _ => {}
            }
            continue;
        }
        match c {
            '"' => in_string = true,
            '{' => depth += 1,
            '}' => {
                depth = depth.checked_sub(1)?;
                if depth == 0 {
                    return Some(i + 1);
                }
            }
            _ => {}
        }
    }
    None
}

/// Lower-case alphanumeric words joined by `-`, a leading number dropped (`"1. Gripper -
/// Cylinder"` -> `gripper-cylinder`).
fn normalise_name(name: &str) -> String {
    let lower = name.to_ascii_lowercase();
    let mut words: Vec<&str> = lower
        .split(|c: char| !c.is_ascii_alphanumeric())
        .filter(|w| !w.is_empty())
        .collect();
    if words.len() > 1 && words[0].bytes().all(|b| b.is_ascii_digit()) {
        words.remove(0);
    }
    words.join("-")
}

/// Which relationship (spec index) an answer key names: its name, the reversed pair, or its
/// number in the prompt (1-based).
fn relationship_of(key: &str, table: &TaskTable) -> Option<usize> {
    let trimmed = key.trim();
    if let Ok(number) = trimmed.parse::<usize>() {
        return (1..=table.relationships.len())
            .contains(&number)
            .then(|| number - 1);
    }
    let key = normalise_name(trimmed);
    table.relationships.iter().position(|r| {
        let a = table.entities[usize::from(r.a)].name;
        let b = table.entities[usize::from(r.b)].name;
        key == normalise_name(r.name) || key == normalise_name(&format!("{b}-{a}"))
    })
}

fn choice_of(value: &Value, what: &str) -> Result<Choice, String> {
    match value {
        Value::String(text) => Choice::parse(text).ok_or_else(|| {
            format!(
                "{what} is \"{}\"; expected \"first\", \"second\" or \"equal\"",
                shown(text)
            )
        }),
        other => Err(format!(
            "{what} is {}; expected \"first\", \"second\" or \"equal\"",
            shown(&other.to_string())
        )),
    }
}

/// Reply text as an error message may show it: control characters escaped (a reply cannot
/// drive the terminal), at most 80 characters.
fn shown(text: &str) -> String {
    let escaped: String = text.escape_debug().take(80).collect();
    if escaped.len() < text.escape_debug().count() {
        format!("{escaped}...")
    } else {
        escaped
    }
}

/// Parses the assistant's answer (module docs) into the importance labels (spec order) and
/// the progress label, in the sign convention of [`Preference`](crate::Preference). Errors
/// say what is missing or wrong.
pub fn parse_answer(content: &str, table: &TaskTable) -> Result<(Vec<i8>, i8), String> {
    if content.len() > MAX_REPLY_LEN {
        return Err(format!(
            "the reply is {} bytes, more than the {MAX_REPLY_LEN} an answer can need",
            content.len()
        ));
    }
    let object = extract_json_object(content).ok_or("the reply holds no JSON object")?;
    let names: Vec<&str> = table.relationships.iter().map(|r| r.name).collect();
    let importance = match object.get("importance") {
        None => return Err("the JSON object has no \"importance\"".into()),
        Some(Value::Object(map)) => {
            let mut labels: Vec<Option<i8>> = vec![None; names.len()];
            let mut unknown = Vec::new();
            for (key, value) in map {
                let Some(k) = relationship_of(key, table) else {
                    if unknown.len() < 8 {
                        unknown.push(format!("\"{}\"", shown(key)));
                    }
                    continue;
                };
                let label =
                    choice_of(value, &format!("importance of {}", names[k]))?.importance_label();
                if labels[k].is_some_and(|previous| previous != label) {
                    return Err(format!(
                        "importance of {} is given twice, differently",
                        names[k]
                    ));
                }
                labels[k] = Some(label);
            }
            let missing: Vec<&str> = names
                .iter()
                .zip(&labels)
                .filter(|(_, label)| label.is_none())
                .map(|(name, _)| *name)
                .collect();
            if !missing.is_empty() {
                let unknown = if unknown.is_empty() {
                    String::new()
                } else {
                    format!(" (unknown keys: {})", unknown.join(", "))
                };
                return Err(format!(
                    "\"importance\" lacks {}{unknown}",
                    missing.join(", ")
                ));
            }
            labels.into_iter().flatten().collect()
        }
        // A list in relationship order is accepted too.
        Some(Value::Array(values)) if values.len() == names.len() => values
            .iter()
            .zip(&names)
            .map(|(value, name)| {
                choice_of(value, &format!("importance of {name}")).map(Choice::importance_label)
            })
            .collect::<Result<Vec<i8>, String>>()?,
        Some(other) => {
            return Err(format!(
                "\"importance\" is {other}; expected an object with one entry per relationship ({})",
                names.join(", ")
            ));
        }
    };
    let progress = match object.get("progress") {
        None => return Err("the JSON object has no \"progress\"".into()),
        Some(value) => choice_of(value, "progress")?.progress_label(),
    };
    Ok((importance, progress))
}

/// Text cut to at most `max` characters, with a note of the full length when cut.
pub fn truncate(text: &str, max: usize) -> String {
    match text.char_indices().nth(max) {
        None => text.to_string(),
        Some((cut, _)) => format!("{}... ({} bytes in all)", &text[..cut], text.len()),
    }
}

/// Counters of a client's work.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct VlmStats {
    /// HTTP requests sent (retries included).
    pub requests: u64,
    /// Comparisons answered from the cache.
    pub cache_hits: u64,
    /// Retries (requests after a failed attempt).
    pub retries: u64,
}

#[derive(Serialize, Deserialize)]
struct CacheEntry {
    key: String,
    request_bytes: usize,
    model: String,
    content: String,
}

/// Why one attempt failed.
enum Failure {
    /// Worth retrying: transport error, timeout, 429, 5xx.
    Transient(String),
    /// The server answered, but the answer did not parse: the reason and the reply.
    Parse(String, String),
    /// Not worth retrying: another HTTP error.
    Fatal(String),
}

/// The client (module docs).
#[derive(Debug)]
pub struct VlmClient {
    config: VlmConfig,
    url: String,
    agent: ureq::Agent,
    stats: VlmStats,
}

impl VlmClient {
    /// A client for `config`. Errors on an endpoint that is not an `http://` URL (or
    /// `https://` in a build with the `tls` feature) or an empty model name.
    pub fn new(config: VlmConfig) -> Result<Self, String> {
        let url = chat_url(&config.endpoint);
        if url.starts_with("https://") && !cfg!(feature = "tls") {
            return Err(format!(
                "endpoint {url}: HTTPS needs a build with TLS (`cargo build --release -p \
                 rafail-cli --features rafail-annotate/tls`); or use a plain http:// endpoint (a \
                 local vLLM, Ollama or llama.cpp server)"
            ));
        }
        if !url.starts_with("http://") && !url.starts_with("https://") {
            return Err(format!(
                "endpoint `{}` is not an http:// URL; use e.g. http://localhost:8000",
                config.endpoint
            ));
        }
        if config.model.trim().is_empty() {
            return Err("the VLM model name is empty; pass --model NAME".into());
        }
        let agent = ureq::Agent::config_builder()
            .timeout_global(Some(config.timeout))
            .http_status_as_error(false)
            .build()
            .new_agent();
        Ok(VlmClient {
            config,
            url,
            agent,
            stats: VlmStats::default(),
        })
    }

    /// The chat-completions URL requests go to.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// The settings.
    pub fn config(&self) -> &VlmConfig {
        &self.config
    }

    /// What the client did so far.
    pub fn stats(&self) -> VlmStats {
        self.stats
    }

    /// Asks the model to compare the grids `png0` (window 0) and `png1` (window 1) for
    /// `table`'s task; returns the importance labels (spec order) and the progress label.
    /// Served from the cache when the same request was answered before.
    pub fn compare(
        &mut self,
        table: &TaskTable,
        png0: &[u8],
        png1: &[u8],
    ) -> Result<(Vec<i8>, i8), String> {
        let body = request_body(&self.config, table, png0, png1);
        let key = format!("{:016x}", fnv1a64(&body));
        if let Some(labels) = self.cached(&key, body.len(), table) {
            self.stats.cache_hits += 1;
            return Ok(labels);
        }
        let attempts = self.config.retries + 1;
        let mut last = Failure::Transient(String::new());
        for attempt in 0..attempts {
            if attempt > 0 {
                let wait = self
                    .config
                    .backoff
                    .saturating_mul(1 << (attempt - 1).min(16))
                    .min(Duration::from_secs(30));
                std::thread::sleep(wait);
                self.stats.retries += 1;
            }
            self.stats.requests += 1;
            last = match self.post(&body) {
                Ok(content) => match parse_answer(&content, table) {
                    Ok(labels) => {
                        self.store(&key, body.len(), &content)?;
                        return Ok(labels);
                    }
                    Err(reason) => Failure::Parse(reason, content),
                },
                Err(Failure::Fatal(message)) => return Err(message),
                Err(failure) => failure,
            };
        }
        Err(match last {
            Failure::Parse(reason, reply) => format!(
                "the answer of {} did not parse after {attempts} attempt(s): {reason}; last reply: \"{}\"",
                self.config.model,
                truncate(&reply, 400)
            ),
            Failure::Transient(message) | Failure::Fatal(message) => {
                format!("{attempts} attempt(s) failed; the last: {message}")
            }
        })
    }

    /// One HTTP exchange; the assistant message content on success.
    fn post(&self, body: &[u8]) -> Result<String, Failure> {
        let url = &self.url;
        let mut request = self
            .agent
            .post(url)
            .header("Content-Type", "application/json");
        if let Some(key) = &self.config.api_key {
            request = request.header("Authorization", format!("Bearer {key}"));
        }
        let mut response = request
            .send(body)
            .map_err(|e| Failure::Transient(format!("POST {url}: {e}")))?;
        let status = response.status().as_u16();
        let text = response
            .body_mut()
            .read_to_string()
            .map_err(|e| Failure::Transient(format!("POST {url}: reading the response: {e}")))?;
        if status == 429 || status >= 500 {
            return Err(Failure::Transient(format!(
                "POST {url}: HTTP {status}: {}",
                truncate(&text, 400)
            )));
        }
        if !(200..300).contains(&status) {
            return Err(Failure::Fatal(format!(
                "POST {url}: HTTP {status}: {}; check --endpoint (an OpenAI-compatible server) \
                 and --model (a vision model the server serves)",
                truncate(&text, 400)
            )));
        }
        message_content(&text).map_err(|reason| Failure::Parse(reason, text))
    }

    fn cache_path(&self, key: &str) -> Option<PathBuf> {
        self.config
            .cache_dir
            .as_ref()
            .map(|dir| dir.join(format!("{key}.json")))
    }

    fn cached(&self, key: &str, request_bytes: usize, table: &TaskTable) -> Option<(Vec<i8>, i8)> {
        let text = fs::read_to_string(self.cache_path(key)?).ok()?;
        let entry: CacheEntry = serde_json::from_str(&text).ok()?;
        if entry.key != key || entry.request_bytes != request_bytes {
            return None;
        }
        parse_answer(&entry.content, table).ok()
    }

    fn store(&self, key: &str, request_bytes: usize, content: &str) -> Result<(), String> {
        let Some(path) = self.cache_path(key) else {
            return Ok(());
        };
        let entry = CacheEntry {
            key: key.to_string(),
            request_bytes,
            model: self.config.model.clone(),
            content: content.to_string(),
        };
        write_atomically(
            &path,
            &serde_json::to_vec(&entry).expect("an entry serialises"),
        )
        .map_err(|e| format!("cache {}: {e}", path.display()))
    }
}

/// Writes `bytes` to `path` complete or not at all (`runtime::files`), creating the directory.
fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    if let Some(dir) = path.parent() {
        fs::create_dir_all(dir)?;
    }
    firmware_like_runtime::files::write_atomically(path, bytes)
}

/// `choices[0].message.content` of a chat-completion response (a string, or a list of text
/// parts).
fn message_content(response: &str) -> Result<String, String> {
    let value: Value = serde_json::from_str(response)
        .map_err(|e| format!("the response is not JSON ({e}); is this a chat-completions API?"))?;
    let choice = &value["choices"][0];
    let content = &choice["message"]["content"];
    let text = match content {
        Value::String(text) => text.clone(),
        Value::Array(parts) => parts
            .iter()
            .filter_map(|part| part["text"].as_str())
            .collect::<Vec<_>>()
            .join(""),
        _ => String::new(),
    };
    if text.trim().is_empty() {
        let finish = choice["finish_reason"].as_str().unwrap_or("unknown");
        let hint = if finish == "length" {
            "; the answer ran out of tokens: raise --max-tokens"
        } else {
            ""
        };
        return Err(format!(
            "the response has no choices[0].message.content (finish_reason {finish}){hint}"
        ));
    }
    Ok(text)
}

#[cfg(test)]
mod tests {
    use super::*;
    use firmware_like_runtime::tables::{EntityInfo, EntityKind, RelationshipInfo};

    fn table() -> TaskTable {
        static ENTITIES: [EntityInfo; 3] = [
            EntityInfo {
                name: "gripper",
                prompt: "robot gripper",
                kind: EntityKind::RobotPart,
            },
            EntityInfo {
                name: "cylinder",
                prompt: "small cylinder",
                kind: EntityKind::MovableObject,
            },
            EntityInfo {
                name: "bowl",
                prompt: "small bowl",
                kind: EntityKind::MovableObject,
            },
        ];
        static RELATIONSHIPS: [RelationshipInfo; 3] = [
            RelationshipInfo {
                name: "gripper-cylinder",
                a: 0,
                b: 1,
            },
            RelationshipInfo {
                name: "gripper-bowl",
                a: 0,
                b: 2,
            },
            RelationshipInfo {
                name: "cylinder-bowl",
                a: 1,
                b: 2,
            },
        ];
        // Any compiled table for the fields the prompt does not use.
        TaskTable {
            name: "pickplace",
            description: "Pick the cylinder and place it in the bowl.",
            entities: &ENTITIES,
            relationships: &RELATIONSHIPS,
            ..*rafail::TASKS[0]
        }
    }

    #[test]
    fn choices_map_onto_the_sign_convention() {
        // Importance: more important in window 0 is -1, in window 1 is +1.
        assert_eq!(Choice::First.importance_label(), -1);
        assert_eq!(Choice::Second.importance_label(), 1);
        assert_eq!(Choice::Equal.importance_label(), 0);
        // Progress +1 means window 0 is earlier; "the second shows further progress" says so.
        assert_eq!(Choice::Second.progress_label(), 1);
        assert_eq!(Choice::First.progress_label(), -1);
        assert_eq!(Choice::Equal.progress_label(), 0);
        assert_eq!(Choice::parse(" First "), Some(Choice::First));
        assert_eq!(Choice::parse("second sequence"), Some(Choice::Second));
        assert_eq!(Choice::parse("same"), Some(Choice::Equal));
        assert_eq!(Choice::parse("firstly"), None);
        assert_eq!(Choice::parse(""), None);
    }

    #[test]
    fn answers_parse_with_fences_text_and_loose_keys() {
        let table = table();
        let plain = r#"{"importance": {"gripper-cylinder": "first", "gripper-bowl": "equal", "cylinder-bowl": "second"}, "progress": "second"}"#;
        assert_eq!(parse_answer(plain, &table), Ok((vec![-1, 0, 1], 1)));
        let fenced = format!("Here you go:\n```json\n{plain}\n```\nHope this helps.");
        assert_eq!(parse_answer(&fenced, &table), Ok((vec![-1, 0, 1], 1)));
        let chatty = format!("<think>maybe {{\"a\": 1}}</think>Sure! {plain} That is all.");
        assert_eq!(parse_answer(&chatty, &table), Ok((vec![-1, 0, 1], 1)));
        let loose = r#"{"progress": "First", "importance": {"1. Gripper - Cylinder": "Second", "bowl-gripper": "first", "3": "equal"}}"#;
        assert_eq!(parse_answer(loose, &table), Ok((vec![1, -1, 0], -1)));
        let list = r#"{"importance": ["equal", "equal", "first"], "progress": "equal"}"#;
        assert_eq!(parse_answer(list, &table), Ok((vec![0, 0, -1], 0)));
    }

    #[test]
    fn bad_answers_say_what_is_wrong() {
        let table = table();
        let err = |text: &str| parse_answer(text, &table).unwrap_err();
        assert_eq!(err("I cannot tell."), "the reply holds no JSON object");
        assert!(err(r#"{"progress": "first"}"#).contains("no \"importance\""));
        let missing = err(
            r#"{"importance": {"gripper-cylinder": "first", "gripper-table": "equal"}, "progress": "first"}"#,
        );
        assert_eq!(
            missing,
            "\"importance\" lacks gripper-bowl, cylinder-bowl (unknown keys: \"gripper-table\")"
        );
        let bad_value = err(
            r#"{"importance": {"gripper-cylinder": "more", "gripper-bowl": "equal", "cylinder-bowl": "equal"}, "progress": "first"}"#,
        );
        assert!(
            bad_value.contains("importance of gripper-cylinder is \"more\""),
            "{bad_value}"
        );
        let no_progress = err(r#"{"importance": ["first", "first", "first"]}"#);
        assert!(no_progress.contains("no \"progress\""), "{no_progress}");
        let number = err(r#"{"importance": ["first", "first", "first"], "progress": 1}"#);
        assert!(number.contains("progress is 1"), "{number}");
    }

    #[test]
    fn urls_hashes_and_truncation() {
        assert_eq!(
            chat_url("http://h:8000"),
            "http://h:8000/v1/chat/completions"
        );
        assert_eq!(
            chat_url("http://h:8000/v1/"),
            "http://h:8000/v1/chat/completions"
        );
        assert_eq!(
            chat_url("http://h/api/v1/chat/completions"),
            "http://h/api/v1/chat/completions"
        );
        // Reference values of FNV-1a 64.
        assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(truncate("abc", 5), "abc");
        assert_eq!(truncate("abcdef", 3), "abc... (6 bytes in all)");
        assert_eq!(
            VlmClient::new(VlmConfig::new("https://x", "m")).is_ok(),
            cfg!(feature = "tls")
        );
        assert!(VlmClient::new(VlmConfig::new("localhost:8000", "m")).is_err());
        assert!(VlmClient::new(VlmConfig::new("http://localhost:1", " ")).is_err());
    }

    #[test]
    fn the_request_has_the_prompt_and_two_images() {
        let table = table();
        let mut config = VlmConfig::new("http://x", "qwen");
        let body = request_body(&config, &table, b"png0", b"png1");
        assert_eq!(body, request_body(&config, &table, b"png0", b"png1"));
        let value: Value = serde_json::from_slice(&body).unwrap();
        assert_eq!(value["model"], "qwen");
        assert_eq!(value["temperature"], 0.0);
        assert_eq!(value["response_format"]["type"], "json_object");
        assert!(value.get("max_tokens").is_none());
        assert_eq!(value["messages"][0]["role"], "system");
        let parts = value["messages"][1]["content"].as_array().unwrap();
        let kinds: Vec<&str> = parts.iter().map(|p| p["type"].as_str().unwrap()).collect();
        assert_eq!(
            kinds,
            ["text", "text", "image_url", "text", "image_url", "text"]
        );
        assert_eq!(
            parts[2]["image_url"]["url"],
            "data:image/png;base64,cG5nMA=="
        );
        let intro = parts[0]["text"].as_str().unwrap();
        assert!(intro.contains("2. gripper-bowl: the robot gripper and the small bowl"));
        let question = parts[5]["text"].as_str().unwrap();
        assert!(question.contains("\"cylinder-bowl\": \"first\" or \"second\" or \"equal\""));
        config.json_mode = false;
        config.max_tokens = Some(256);
        let value: Value =
            serde_json::from_slice(&request_body(&config, &table, b"", b"")).unwrap();
        assert!(value.get("response_format").is_none());
        assert_eq!(value["max_tokens"], 256);
    }

    #[test]
    fn completions_without_content_are_explained() {
        assert_eq!(
            message_content(r#"{"choices":[{"message":{"content":"hi"}}]}"#),
            Ok("hi".into())
        );
        assert_eq!(
            message_content(
                r#"{"choices":[{"message":{"content":[{"type":"text","text":"h"},{"type":"text","text":"i"}]}}]}"#
            ),
            Ok("hi".into())
        );
        let err = message_content(
            r#"{"choices":[{"message":{"content":null},"finish_reason":"length"}]}"#,
        )
        .unwrap_err();
        assert!(err.contains("--max-tokens"), "{err}");
        assert!(message_content("<html>").unwrap_err().contains("not JSON"));
    }

    /// Hostile replies at scale: valid answers (bare, fenced, after a `<think>` block, with
    /// prose around them), then mutated (bytes replaced by JSON punctuation, control and
    /// escape characters, truncation, splices, duplicated keys): `parse_answer` returns labels
    /// or a message, never panics, and its messages carry no raw control characters.
    #[test]
    fn the_reply_parser_survives_100k_mutated_replies() {
        use firmware_like_runtime::prng::SplitMix64;
        let table = table();
        let words = [
            "first",
            "second",
            "equal",
            "First sequence",
            "tie",
            "\\u001b[2J",
            "7",
        ];
        let punct = b"{}[]\":,\\\x1b\n\t`<>/ ";
        let mut rng = SplitMix64::new(0x7e11_5eed);
        let mut parsed = 0;
        for case in 0..100_000_u64 {
            let mut word = || words[(rng.next_u64() % words.len() as u64) as usize];
            let answer = format!(
                "{{\"importance\": {{\"gripper-cylinder\": \"{}\", \"gripper-bowl\": \"{}\", \"cylinder-bowl\": \"{}\"}}, \"progress\": \"{}\"}}",
                word(),
                word(),
                word(),
                word()
            );
            let framed = match case % 4 {
                0 => answer,
                1 => format!("```json\n{answer}\n```"),
                2 => format!("<think>{{ not json }}</think>{answer}"),
                _ => format!("Here you go: {answer} Hope this helps {{"),
            };
            let mut bytes = framed.into_bytes();
            for _ in 0..rng.next_u64() % 4 {
                let at = (rng.next_u64() % bytes.len().max(1) as u64) as usize;
                match rng.next_u64() % 4 {
                    0 if at < bytes.len() => {
                        bytes[at] = punct[(rng.next_u64() % punct.len() as u64) as usize];
                    }
                    1 => bytes.truncate(at),
                    2 => {
                        let copy = bytes[at..].to_vec();
                        bytes.extend_from_slice(&copy);
                    }
                    _ => bytes.insert(at.min(bytes.len()), b'{'),
                }
            }
            let reply = String::from_utf8_lossy(&bytes);
            match parse_answer(&reply, &table) {
                Ok((labels, _)) => {
                    assert_eq!(labels.len(), 3);
                    parsed += 1;
                }
                Err(e) => assert!(
                    !e.chars().any(|c| c.is_control() && c != '\n'),
                    "case {case}: raw control character in {e:?}"
                ),
            }
        }
        assert!(parsed > 1000, "the valid path is exercised: {parsed}");
        // Nothing but braces, the longest reply accepted: refused after a bounded search.
        let braces = "{".repeat(MAX_REPLY_LEN);
        assert!(parse_answer(&braces, &table).is_err());
        let longer = "{".repeat(MAX_REPLY_LEN + 1);
        assert!(
            parse_answer(&longer, &table)
                .unwrap_err()
                .contains("more than")
        );
    }
}
