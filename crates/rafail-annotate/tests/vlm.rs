//! The VLM annotator against a local HTTP server that answers like an OpenAI-compatible
//! chat-completions server (vLLM): request checks, the mapping of answers onto the sign
//! convention, retries after server errors and timeouts, unparseable answers, and the cache.

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use base64::Engine;
use common::*;
use rafail_annotate::{AnnotateOptions, Annotator, VlmConfig, annotate};
use serde_json::{Value, json};

/// One request as the server saw it.
#[derive(Clone, Debug)]
struct Seen {
    path: String,
    authorization: Option<String>,
    body: Value,
}

/// What the handler answers: HTTP status and body.
type Handler = dyn Fn(usize, &Seen) -> (u16, String) + Send + Sync;

/// A chat-completions server on 127.0.0.1 (one thread per connection, `Connection: close`).
struct Server {
    url: String,
    seen: Arc<Mutex<Vec<Seen>>>,
    count: Arc<AtomicUsize>,
}

impl Server {
    fn start(handler: Box<Handler>) -> Server {
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
        let url = format!("http://{}", listener.local_addr().unwrap());
        let seen = Arc::new(Mutex::new(Vec::new()));
        let count = Arc::new(AtomicUsize::new(0));
        let handler: Arc<Handler> = Arc::from(handler);
        let (seen2, count2) = (seen.clone(), count.clone());
        std::thread::spawn(move || {
            for stream in listener.incoming() {
                let Ok(stream) = stream else { continue };
                let (seen, count, handler) = (seen2.clone(), count2.clone(), handler.clone());
                std::thread::spawn(move || serve(stream, &seen, &count, &*handler));
            }
        });
        Server { url, seen, count }
    }

    fn requests(&self) -> usize {
        self.count.load(Ordering::SeqCst)
    }
}

fn serve(stream: TcpStream, seen: &Mutex<Vec<Seen>>, count: &AtomicUsize, handler: &Handler) {
    let mut reader = BufReader::new(stream.try_clone().unwrap());
    let mut request_line = String::new();
    if reader.read_line(&mut request_line).unwrap_or(0) == 0 {
        return;
    }
    let mut parts = request_line.split_whitespace();
    let (method, path) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let (mut length, mut authorization) = (0usize, None);
    loop {
        let mut line = String::new();
        reader.read_line(&mut line).unwrap();
        let line = line.trim_end();
        if line.is_empty() {
            break;
        }
        let (name, value) = line.split_once(':').unwrap();
        match name.to_ascii_lowercase().as_str() {
            "content-length" => length = value.trim().parse().unwrap(),
            "authorization" => authorization = Some(value.trim().to_string()),
            _ => {}
        }
    }
    let mut body = vec![0; length];
    reader.read_exact(&mut body).unwrap();
    assert_eq!(method, "POST");
    let request = Seen {
        path: path.to_string(),
        authorization,
        body: serde_json::from_slice(&body).expect("the request body is JSON"),
    };
    let index = count.fetch_add(1, Ordering::SeqCst);
    seen.lock().unwrap().push(request.clone());
    let (status, text) = handler(index, &request);
    let reason = if status == 200 { "OK" } else { "Error" };
    let response = format!(
        "HTTP/1.1 {status} {reason}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{text}",
        text.len()
    );
    let mut stream = stream;
    // The client may have given up (timeout tests); a failed write is fine then.
    let _ = stream.write_all(response.as_bytes());
}

/// A vLLM-style chat.completion response carrying `content`.
fn completion(content: &str) -> String {
    json!({
        "id": "chatcmpl-test",
        "object": "chat.completion",
        "created": 1_700_000_000,
        "model": "test-vlm",
        "choices": [{
            "index": 0,
            "message": {"role": "assistant", "content": content, "tool_calls": []},
            "logprobs": null,
            "finish_reason": "stop",
            "stop_reason": null
        }],
        "usage": {"prompt_tokens": 1200, "total_tokens": 1240, "completion_tokens": 40}
    })
    .to_string()
}

/// The images of a request, decoded: (width, height, RGB).
fn images(request: &Seen) -> Vec<(u32, u32, Vec<u8>)> {
    let parts = request.body["messages"][1]["content"].as_array().unwrap();
    parts
        .iter()
        .filter(|p| p["type"] == "image_url")
        .map(|p| {
            let url = p["image_url"]["url"].as_str().unwrap();
            let data = url
                .strip_prefix("data:image/png;base64,")
                .expect("PNG data URL");
            let bytes = base64::engine::general_purpose::STANDARD
                .decode(data)
                .unwrap();
            let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
                .read_info()
                .unwrap();
            let mut rgb = vec![0; reader.output_buffer_size().unwrap()];
            let info = reader.next_frame(&mut rgb).unwrap();
            assert_eq!(info.color_type, png::ColorType::Rgb);
            (info.width, info.height, rgb)
        })
        .collect()
}

/// The answer of a model that reads the progress off the red channel of the first frame (top
/// left pixel): progress "first" when the first sequence is further; relationship 0 "first"
/// when the first sequence is further (it matters later), the others "second" and "equal"
/// alternately. Odd requests wrap the JSON in a fence with chatter, like small models do.
fn reasoned_answer(index: usize, request: &Seen) -> (u16, String) {
    let images = images(request);
    assert_eq!(images.len(), 2);
    let (red0, red1) = (images[0].2[0], images[1].2[0]);
    let further = match red0.cmp(&red1) {
        std::cmp::Ordering::Greater => "first",
        std::cmp::Ordering::Less => "second",
        std::cmp::Ordering::Equal => "equal",
    };
    let mut importance = serde_json::Map::new();
    for (k, relationship) in table().relationships.iter().enumerate() {
        let choice = match k {
            0 => further,
            k if k % 2 == 1 => "second",
            _ => "equal",
        };
        importance.insert(relationship.name.into(), choice.into());
    }
    let answer = json!({"importance": importance, "progress": further}).to_string();
    let content = if index % 2 == 1 {
        format!("Sure, here is my comparison.\n```json\n{answer}\n```")
    } else {
        answer
    };
    (200, completion(&content))
}

fn vlm_options(
    server: &Server,
    pairs: usize,
    configure: impl FnOnce(&mut VlmConfig),
) -> AnnotateOptions {
    let mut config = VlmConfig::new(&server.url, "test-vlm");
    config.backoff = Duration::from_millis(1);
    config.timeout = Duration::from_secs(20);
    configure(&mut config);
    AnnotateOptions {
        pairs,
        seed: 3,
        annotator: Annotator::Vlm(config),
    }
}

#[test]
fn answers_map_onto_the_sign_convention() {
    let scratch = Scratch::new("vlm-signs");
    let store = write_store(&scratch.path("demos.zarr"), &EPISODES, true, false);
    let server = Server::start(Box::new(reasoned_answer));
    let options = vlm_options(&server, 16, |c| {
        c.endpoint = format!("{}/v1/", server.url);
        c.api_key = Some("secret".into());
    });
    let annotation = annotate(&store, table(), &options, &|| {}).unwrap();
    assert_eq!(annotation.header.annotator, "vlm:test-vlm");
    let stats = annotation.vlm.unwrap();
    assert_eq!(
        (stats.requests, stats.retries, stats.cache_hits),
        (16, 0, 0)
    );
    assert_eq!(server.requests(), 16);

    let r = table().relationships.len();
    let mut strict_progress = 0;
    for pref in &annotation.prefs {
        let red_of =
            |w: rafail_annotate::Window| red(w.start as usize, EPISODES[w.episode as usize].0);
        let (red0, red1) = (red_of(pref.window0), red_of(pref.window1));
        // Window 0 earlier (less red) <=> the model says the second is further <=> +1.
        let progress = match red0.cmp(&red1) {
            std::cmp::Ordering::Less => 1,
            std::cmp::Ordering::Greater => -1,
            std::cmp::Ordering::Equal => 0,
        };
        assert_eq!(pref.progress, progress, "{pref:?}");
        strict_progress += i32::from(progress != 0);
        // Relationship 0 matters in the later window: "first" when window 0 is later, which
        // is importance -1 (more important in window 0) and progress -1 (window 0 later).
        let importance0 = -i8::from(red0 > red1) + i8::from(red0 < red1);
        assert_eq!(pref.importance[0], importance0, "{pref:?}");
        assert_eq!(pref.importance[0], pref.progress, "{pref:?}");
        for k in 1..r {
            assert_eq!(
                pref.importance[k],
                if k % 2 == 1 { 1 } else { 0 },
                "{pref:?}"
            );
        }
        assert_ne!(pref.window0.episode, 1, "the failed episode is not shown");
        assert_ne!(pref.window1.episode, 1, "the failed episode is not shown");
    }
    assert!(strict_progress > 8);

    // What the server saw: the path, the model, the key, the prompt and two 2x2 grids.
    let seen = server.seen.lock().unwrap();
    let request = &seen[0];
    assert_eq!(request.path, "/v1/chat/completions");
    assert_eq!(request.authorization.as_deref(), Some("Bearer secret"));
    assert_eq!(request.body["model"], "test-vlm");
    assert_eq!(request.body["temperature"], 0.0);
    assert_eq!(request.body["messages"][0]["role"], "system");
    let text: String = request.body["messages"][1]["content"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|p| p["text"].as_str())
        .collect();
    assert!(text.contains(table().description.trim()), "{text}");
    for relationship in table().relationships {
        assert!(text.contains(relationship.name), "{text}");
    }
    let grids = images(request);
    let gutter = rafail_annotate::grid::GUTTER as u32;
    for (width, height, rgb) in &grids {
        assert_eq!(
            (*width, *height),
            (2 * W as u32 + gutter, 2 * H as u32 + gutter)
        );
        // Frame 4 (bottom right) is three steps after frame 1 (top left): redder.
        let last = ((width * height - 1) * 3) as usize;
        assert!(rgb[last] > rgb[0]);
    }
    let first = annotation.prefs[0].window0;
    assert_eq!(
        grids[0].2[1], first.episode as u8,
        "the first image is window 0 (green = episode)"
    );
}

#[test]
fn server_errors_and_timeouts_are_retried() {
    let scratch = Scratch::new("vlm-retry");
    let store = write_store(&scratch.path("demos.zarr"), &EPISODES, true, false);
    let server = Server::start(Box::new(|index, request| match index {
        0 => (
            500,
            r#"{"object":"error","message":"CUDA out of memory","code":500}"#.into(),
        ),
        1 => {
            // Longer than the client's timeout.
            std::thread::sleep(Duration::from_millis(1500));
            reasoned_answer(index, request)
        }
        _ => reasoned_answer(index, request),
    }));
    let options = vlm_options(&server, 3, |c| {
        c.retries = 2;
        c.timeout = Duration::from_millis(500);
    });
    let annotation = annotate(&store, table(), &options, &|| {}).unwrap();
    let stats = annotation.vlm.unwrap();
    assert_eq!(annotation.prefs.len(), 3);
    assert_eq!((stats.requests, stats.retries), (5, 2));
    assert_eq!(server.requests(), 5);

    // Retries run out: the error says how often and what the server said last.
    let failing = Server::start(Box::new(|_, _| (503, "model is loading".into())));
    let options = vlm_options(&failing, 3, |c| c.retries = 1);
    let err = annotate(&store, table(), &options, &|| {}).unwrap_err();
    assert!(err.starts_with("pair 0 (episode "), "{err}");
    assert!(err.contains("2 attempt(s) failed"), "{err}");
    assert!(err.contains("HTTP 503: model is loading"), "{err}");
    assert_eq!(failing.requests(), 2);
}

#[test]
fn client_errors_are_not_retried() {
    let scratch = Scratch::new("vlm-404");
    let store = write_store(&scratch.path("demos.zarr"), &EPISODES, true, false);
    let server = Server::start(Box::new(|_, _| {
        (
            404,
            r#"{"object":"error","message":"The model `test-vlm` does not exist.","code":404}"#
                .into(),
        )
    }));
    let err = annotate(&store, table(), &vlm_options(&server, 2, |_| {}), &|| {}).unwrap_err();
    assert!(err.contains("HTTP 404"), "{err}");
    assert!(err.contains("does not exist"), "{err}");
    assert!(err.contains("--model"), "{err}");
    assert_eq!(server.requests(), 1);
}

#[test]
fn garbage_answers_fail_naming_the_pair_and_quoting_the_reply() {
    let scratch = Scratch::new("vlm-garbage");
    let store = write_store(&scratch.path("demos.zarr"), &EPISODES, true, false);
    let server = Server::start(Box::new(|_, _| {
        (
            200,
            completion("I think the first one shows the cylinder more clearly."),
        )
    }));
    let options = vlm_options(&server, 4, |c| c.retries = 2);
    let err = annotate(&store, table(), &options, &|| {}).unwrap_err();
    assert!(err.starts_with("pair 0 (episode "), "{err}");
    assert!(
        err.contains("the answer of test-vlm did not parse after 3 attempt(s): the reply holds no JSON object"),
        "{err}"
    );
    assert!(
        err.contains("last reply: \"I think the first one shows the cylinder more clearly.\""),
        "{err}"
    );
    assert_eq!(server.requests(), 3);

    // A reply that is JSON but misses a relationship names it; long replies are truncated.
    let name = table().relationships[0].name;
    let server = Server::start(Box::new(move |_, _| {
        let padding = "x".repeat(2000);
        (
            200,
            completion(&format!(
                "{{\"importance\": {{}}, \"progress\": \"first\", \"note\": \"{padding}\"}}"
            )),
        )
    }));
    let options = vlm_options(&server, 1, |c| c.retries = 0);
    let err = annotate(&store, table(), &options, &|| {}).unwrap_err();
    assert!(
        err.contains(&format!("\"importance\" lacks {name}")),
        "{err}"
    );
    assert!(err.contains("bytes in all)"), "{err}");
    assert!(err.len() < 1500, "{} bytes: {err}", err.len());

    // Not a chat completion at all.
    let server = Server::start(Box::new(|_, _| (200, "<html>hello</html>".into())));
    let options = vlm_options(&server, 1, |c| c.retries = 0);
    let err = annotate(&store, table(), &options, &|| {}).unwrap_err();
    assert!(err.contains("not JSON"), "{err}");
    assert!(err.contains("<html>hello</html>"), "{err}");
}

#[test]
fn a_rerun_is_answered_from_the_cache() {
    let scratch = Scratch::new("vlm-cache");
    let store = write_store(&scratch.path("demos.zarr"), &EPISODES, true, false);
    let cache = scratch.path("prefs.jsonl.cache");
    let server = Server::start(Box::new(reasoned_answer));
    let options = vlm_options(&server, 10, |c| c.cache_dir = Some(cache.clone()));
    let first = annotate(&store, table(), &options, &|| {}).unwrap();
    let sent = server.requests();
    let stats = first.vlm.unwrap();
    assert_eq!(stats.requests as usize, sent);
    assert_eq!(stats.requests + stats.cache_hits, 10);
    assert_eq!(std::fs::read_dir(&cache).unwrap().count(), sent);

    let second = annotate(&store, table(), &options, &|| {}).unwrap();
    assert_eq!(server.requests(), sent, "the rerun makes no request");
    let stats = second.vlm.unwrap();
    assert_eq!((stats.requests, stats.cache_hits), (0, 10));
    assert_eq!(second.prefs, first.prefs);

    // Another model is another request: a cache miss.
    let options = vlm_options(&server, 10, |c| {
        c.cache_dir = Some(cache.clone());
        c.model = "other-vlm".into();
    });
    annotate(&store, table(), &options, &|| {}).unwrap();
    assert!(server.requests() > sent);
}
