//! `rafail annotate`: the preference dataset (METHOD.md 2.B) of a demonstration store, window
//! pairs labelled by the oracle (simulated ground truth with noise) or a VLM over an
//! OpenAI-compatible API, written as `prefs.jsonl`.

use std::ffi::OsString;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressStyle};
use rafail_annotate::{AnnotateOptions, Annotation, Annotator, OracleConfig, VlmConfig};
use rafail_data::EpisodeStore;

use crate::fail;

/// Environment variable read for the VLM API key when `--api-key` is not given.
const API_KEY_ENV: &str = "RAFAIL_VLM_API_KEY";

/// Options of `rafail annotate`.
#[derive(Debug, clap::Args)]
pub struct AnnotateArgs {
    /// Store of demonstrations (zarr); only successful episodes are annotated.
    #[arg(long)]
    pub data: PathBuf,
    /// Output file (prefs.jsonl: a header line, then one preference per line).
    #[arg(long)]
    pub out: PathBuf,
    /// Overwrite --out when it exists.
    #[arg(long)]
    pub force: bool,
    /// Who labels: `oracle` (the store's ground-truth importance and progress, with VLM-like
    /// noise; for simulated stores) or `vlm`. Default: `vlm` when --endpoint is given, else
    /// `oracle`.
    #[arg(long, value_parser = ["oracle", "vlm"])]
    pub annotator: Option<String>,
    /// Compiled task the store is for (default: the store's `task` attribute).
    #[arg(long)]
    pub task: Option<String>,
    /// Window pairs to draw and label.
    #[arg(long, default_value_t = 600)]
    pub pairs: usize,
    /// Seed of the pair draw and of the oracle's noise; same seed, same pairs.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,

    /// Probability that a strict oracle label is wrong (reversed or made a tie, equally often).
    #[arg(long, default_value_t = OracleConfig::default().error_rate, help_heading = "Oracle")]
    pub error_rate: f64,
    /// Probability that a strict oracle label is made a tie.
    #[arg(long, default_value_t = OracleConfig::default().tie_rate, help_heading = "Oracle")]
    pub tie_rate: f64,
    /// Window mean importances closer than this are labelled equal.
    #[arg(long, default_value_t = OracleConfig::default().importance_margin, help_heading = "Oracle")]
    pub importance_margin: f32,
    /// Window mean progresses closer than this are labelled equal.
    #[arg(long, default_value_t = OracleConfig::default().progress_margin, help_heading = "Oracle")]
    pub progress_margin: f32,

    /// Server base URL: http://localhost:8000 (vLLM), http://localhost:11434 (Ollama),
    /// http://localhost:8080 (llama.cpp); with or without /v1.
    #[arg(long, help_heading = "VLM")]
    pub endpoint: Option<String>,
    /// Model name as the server knows it (a vision-language model).
    #[arg(long, help_heading = "VLM")]
    pub model: Option<String>,
    /// API key sent as a Bearer token (default: the RAFAIL_VLM_API_KEY environment variable).
    #[arg(long, help_heading = "VLM")]
    pub api_key: Option<String>,
    /// Time limit of one request, in seconds.
    #[arg(long, default_value_t = 120.0, help_heading = "VLM")]
    pub timeout_s: f64,
    /// Retries of a request after a connection error, timeout, HTTP 429/5xx or an answer that
    /// does not parse (waiting 1 s, 2 s, 4 s, ...).
    #[arg(long, default_value_t = 3, help_heading = "VLM")]
    pub retries: u32,
    /// Cache directory of answers, keyed by the request (default: <out>.cache); a rerun or a
    /// resumed run asks the server only what it has not answered.
    #[arg(long, help_heading = "VLM")]
    pub cache: Option<PathBuf>,
    /// Do not read or write the answer cache.
    #[arg(long, help_heading = "VLM")]
    pub no_cache: bool,
    /// Do not send response_format json_object (for servers that reject it).
    #[arg(long, help_heading = "VLM")]
    pub no_json_mode: bool,
    /// max_tokens of each request (default: the server's).
    #[arg(long, help_heading = "VLM")]
    pub max_tokens: Option<u32>,
}

/// `path` with `suffix` appended to its file name.
fn with_suffix(path: &Path, suffix: &str) -> PathBuf {
    let mut name = OsString::from(path.as_os_str());
    name.push(suffix);
    PathBuf::from(name)
}

fn annotator(args: &AnnotateArgs) -> Result<Annotator, String> {
    let kind = match args.annotator.as_deref() {
        Some(kind) => kind,
        None if args.endpoint.is_some() => "vlm",
        None => "oracle",
    };
    if kind == "oracle" {
        return Ok(Annotator::Oracle(OracleConfig {
            importance_margin: args.importance_margin,
            progress_margin: args.progress_margin,
            error_rate: args.error_rate,
            tie_rate: args.tie_rate,
        }));
    }
    let endpoint = args.endpoint.clone().ok_or(
        "--annotator vlm needs --endpoint URL (an OpenAI-compatible server, e.g. \
         http://localhost:8000 for vLLM)",
    )?;
    let model = args
        .model
        .clone()
        .ok_or("--annotator vlm needs --model NAME (a vision-language model the server serves)")?;
    if !(args.timeout_s.is_finite() && args.timeout_s > 0.0) {
        return Err(format!(
            "--timeout-s {} is not a positive number of seconds",
            args.timeout_s
        ));
    }
    let mut config = VlmConfig::new(endpoint, model);
    config.api_key = args
        .api_key
        .clone()
        .or_else(|| std::env::var(API_KEY_ENV).ok())
        .filter(|key| !key.is_empty());
    config.timeout = Duration::from_secs_f64(args.timeout_s);
    config.retries = args.retries;
    config.cache_dir = if args.no_cache {
        None
    } else {
        Some(
            args.cache
                .clone()
                .unwrap_or_else(|| with_suffix(&args.out, ".cache")),
        )
    };
    config.json_mode = !args.no_json_mode;
    config.max_tokens = args.max_tokens;
    Ok(Annotator::Vlm(config))
}

fn open_store(args: &AnnotateArgs) -> Result<(EpisodeStore, &'static rafail::TaskTable), String> {
    let (name, source) = match &args.task {
        Some(name) => (name.clone(), "--task"),
        None => {
            let store = EpisodeStore::open(&args.data).map_err(|e| e.to_string())?;
            (store.layout().task.clone(), "the store's task attribute")
        }
    };
    let table = rafail::task(&name).ok_or_else(|| {
        let compiled: Vec<&str> = rafail::TASKS.iter().map(|t| t.name).collect();
        format!(
            "task `{name}` ({source}) is not compiled into this build (compiled: {})",
            compiled.join(", ")
        )
    })?;
    let store = EpisodeStore::open_for_task(&args.data, table).map_err(|e| e.to_string())?;
    Ok((store, table))
}

/// Writes the file through `<out>.tmp` and a rename, so that a failed write leaves no
/// half-written `prefs.jsonl`.
fn write(out: &Path, annotation: &Annotation) -> Result<(), String> {
    let tmp = with_suffix(out, ".tmp");
    let result = File::create(&tmp).and_then(|file| {
        let mut writer = BufWriter::new(file);
        annotation.write(&mut writer)?;
        writer.flush()
    });
    if let Err(e) = result.and_then(|()| std::fs::rename(&tmp, out)) {
        let _ = std::fs::remove_file(&tmp);
        return Err(format!("{}: cannot write: {e}", out.display()));
    }
    Ok(())
}

fn summary(out: &Path, annotation: &Annotation, cache: Option<&Path>) -> String {
    let counts = annotation.counts();
    let header = &annotation.header;
    let vlm = match annotation.vlm {
        None => String::new(),
        Some(stats) => format!(
            "; {} requests ({} retries), {} answers from the cache{}",
            stats.requests,
            stats.retries,
            stats.cache_hits,
            cache.map_or(String::new(), |dir| format!(" {}", dir.display()))
        ),
    };
    format!(
        "{}: {} pairs of {} labelled by {}: importance {} strict / {} ties, progress {} strict / {} ties{vlm}",
        out.display(),
        annotation.prefs.len(),
        header.task,
        header.annotator,
        counts.importance_strict,
        counts.importance_ties,
        counts.progress_strict,
        counts.progress_ties,
    )
}

/// Runs `rafail annotate`.
pub fn run(args: &AnnotateArgs) -> ExitCode {
    match annotate(args) {
        Ok(line) => {
            println!("{line}");
            ExitCode::SUCCESS
        }
        Err(e) => fail(&e),
    }
}

/// Does the work of `rafail annotate`; the summary line on success.
fn annotate(args: &AnnotateArgs) -> Result<String, String> {
    crate::output::refuse_existing(&args.out, args.force)?;
    let annotator = annotator(args)?;
    let (store, table) = open_store(args)?;
    let cache = match &annotator {
        Annotator::Vlm(config) => config.cache_dir.clone(),
        Annotator::Oracle(_) => None,
    };
    let options = AnnotateOptions {
        pairs: args.pairs,
        seed: args.seed,
        annotator,
    };
    let bar = ProgressBar::new(args.pairs as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{msg:12} [{bar:30}] {pos}/{len} pairs  {elapsed_precise} (eta {eta})",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_message(options.annotator.label());
    let annotation = match rafail_annotate::annotate(&store, table, &options, &|| bar.inc(1)) {
        Ok(annotation) => annotation,
        Err(e) => {
            bar.abandon();
            return Err(e);
        }
    };
    bar.finish_and_clear();
    write(&args.out, &annotation)?;
    Ok(summary(&args.out, &annotation, cache.as_deref()))
}
