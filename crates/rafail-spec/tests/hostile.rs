//! Hostile input (issue 20): lists far over their limits, endless and huge files, files that
//! are not UTF-8, control characters. Each case must end quickly with bounded errors in the
//! usual `file:line: field: message; help: fix` form, never hang, exhaust memory or panic, and
//! no message may carry a raw control character to the terminal.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Generous for a debug build on a loaded machine; the quadratic paths took minutes.
const QUICK: Duration = Duration::from_secs(30);

const TASK: &str = "[task]\nname = \"t\"\ndescription = \"d\"\n";

fn entities(count: usize) -> String {
    let mut out = String::new();
    for i in 0..count {
        let _ = write!(
            out,
            "\n[[entities]]\nname = \"e{i}\"\nprompt = \"p\"\nkind = \"movable_object\"\n"
        );
    }
    out
}

/// Parses `input`, checks it took less than [`QUICK`] and returns its error lines.
fn errors_of(input: &str) -> Vec<String> {
    let start = Instant::now();
    let result = rafail_spec::parse_spec("hostile.toml", input);
    let took = start.elapsed();
    assert!(took < QUICK, "took {took:?}");
    result
        .expect_err("a hostile spec is refused")
        .iter()
        .map(ToString::to_string)
        .collect()
}

fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("hostile-{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn ten_thousand_entities_are_one_error_before_any_pair_is_built() {
    // Without `[[relationships]]` every pair is a relationship: 50 million for 10k entities.
    let input = format!("{TASK}{}", entities(10_000));
    assert_eq!(
        errors_of(&input),
        [
            "hostile.toml:5: entities: declares 10000 entities, over the engine limit of 8; help: keep the 8 entities the task depends on; distractors stay background"
        ]
    );
}

#[test]
fn a_hundred_thousand_relationships_are_one_error_before_any_is_compared() {
    let mut input = format!("{TASK}{}", entities(3));
    for _ in 0..100_000 {
        input.push_str("[[relationships]]\na = \"e0\"\nb = \"e1\"\n");
    }
    let errors = errors_of(&input);
    assert_eq!(errors.len(), 1, "{:?}", &errors[..errors.len().min(3)]);
    assert!(
        errors[0].starts_with(
            "hostile.toml:19: relationships: lists 100000 relationships, over the engine limit of 28"
        ),
        "{}",
        errors[0]
    );
}

#[test]
fn a_hundred_thousand_widths_are_one_error_not_one_per_width() {
    let widths = vec!["0"; 100_000].join(", ");
    let input = format!(
        "{TASK}{}\n[budget]\nencoder_widths = [{widths}]\nrnd_widths = [{widths}]\naux_widths = [{widths}]\n",
        entities(2)
    );
    let errors = errors_of(&input);
    let fields: Vec<&str> = errors
        .iter()
        .map(|e| e.split(": ").nth(1).unwrap_or(""))
        .collect();
    assert_eq!(
        fields,
        [
            "budget.encoder_widths",
            "budget.rnd_widths",
            "budget.aux_widths"
        ]
    );
}

#[test]
fn a_megabyte_name_gives_short_messages() {
    let name = "N".repeat(1 << 20);
    let input = format!(
        "[task]\nname = \"{name}\"\ndescription = \"d\"\n{}\n[[relationships]]\na = \"{name}\"\nb = \"e0\"\n",
        entities(2)
    );
    let errors = errors_of(&input);
    assert_eq!(errors.len(), 2, "{errors:?}");
    for error in &errors {
        assert!(error.len() < 1000, "{} bytes", error.len());
        assert!(error.contains("(1048576 bytes)"), "{error}");
    }
    // The suggested spelling is itself short enough to be valid.
    assert!(
        errors[0].ends_with(&format!("to `{}`", "n".repeat(32))),
        "{}",
        errors[0]
    );
}

#[test]
fn no_message_carries_a_raw_control_character() {
    let esc = "\\u001b[2J\\u009b\\u0007\\u202e";
    let input = format!(
        "[task]\nname = \"{esc}\"\ndescription = \"{esc}\"\n\"{esc}\" = 1\n\n[[entities]]\nname = \"{esc}\"\nprompt = \"{esc}\"\nkind = \"{esc}\"\n\n[[relationships]]\na = \"{esc}\"\nb = \"{esc}x\"\n\n[detection]\ngate_mode = \"{esc}\"\ncalibration = \"{esc}\"\n"
    );
    // The unknown key stops at the parser; without it every rule runs.
    let without_key = input.replace(&format!("\"{esc}\" = 1\n"), "");
    for input in [input, without_key] {
        let errors = errors_of(&input);
        for error in &errors {
            assert!(
                !error.chars().any(|c| c.is_control() || c == '\u{202e}'),
                "{error:?}"
            );
        }
        // The text is shown, escaped, where it is echoed.
        assert!(
            errors
                .iter()
                .any(|e| e.contains("`\\u{1b}[2J\\u{9b}\\u{7}\\u{202e}"))
        );
    }
}

#[cfg(unix)]
#[test]
fn dev_zero_is_refused_after_the_limit() {
    let start = Instant::now();
    let error = rafail_spec::read_spec("/dev/zero".as_ref(), "/dev/zero").unwrap_err();
    assert!(start.elapsed() < QUICK);
    assert_eq!(
        error.to_string(),
        "/dev/zero: cannot read: larger than 1048576 bytes, the most read from a spec file; help: a task spec is a few kilobytes of TOML (see task-specs/README.md); check that the path names a spec, not a device, pipe or data file"
    );
}

#[test]
fn the_build_refuses_a_spec_over_the_limit() {
    let dir = scratch("large");
    let limit = usize::try_from(rafail_spec::MAX_SPEC_FILE_BYTES).unwrap();
    // A comment, so that only the size is wrong with it.
    let mut text = format!("{TASK}{}#", entities(2));
    text.push_str(&"x".repeat(limit + 1 - text.len()));
    std::fs::write(dir.join("large.toml"), &text).unwrap();
    let error = rafail_spec::compile_dir(&dir, &dir, None, "RAFAIL_TASKS").unwrap_err();
    assert_eq!(
        error.lines(),
        [
            "large.toml: cannot read: larger than 1048576 bytes, the most read from a spec file; help: a task spec is a few kilobytes of TOML (see task-specs/README.md); check that the path names a spec, not a device, pipe or data file"
        ]
    );
    // One byte less is read and parsed.
    text.pop();
    std::fs::write(dir.join("large.toml"), &text).unwrap();
    let compiled = rafail_spec::compile_dir(&dir, &dir, None, "RAFAIL_TASKS").unwrap();
    assert_eq!(compiled.all_tasks, ["t"]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_build_names_the_line_of_a_non_utf8_byte() {
    let dir = scratch("latin1");
    let mut text = format!("{TASK}{}", entities(2)).into_bytes();
    text.extend_from_slice(b"# caf\xe9\n");
    std::fs::write(dir.join("latin1.toml"), &text).unwrap();
    let error = rafail_spec::compile_dir(&dir, &dir, None, "RAFAIL_TASKS").unwrap_err();
    assert_eq!(
        error.lines(),
        [
            "latin1.toml:14: encoding: byte 0xE9 at column 6 is not UTF-8; a spec is UTF-8 text, as TOML requires; help: save the file as UTF-8 (for example `iconv -f latin1 -t utf-8`)"
        ]
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The shipped specs mutated 100,000 times (bytes replaced by TOML punctuation, lines dropped,
/// duplicated or swapped, text cut, huge numbers): the parser answers a spec or errors, never
/// panics, and its messages carry no raw control character.
#[test]
fn mutated_specs_are_parsed_or_refused_never_a_panic() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../task-specs");
    let specs: Vec<String> = ["pickplace.toml", "pouring.toml", "uprighting.toml"]
        .iter()
        .map(|f| std::fs::read_to_string(root.join(f)).unwrap())
        .collect();
    let punct = [
        "=",
        "[",
        "]",
        "\"",
        "\n",
        "#",
        ",",
        "{",
        "}",
        "1e400",
        "-9223372036854775809",
        "\u{1b}",
        "'''",
        ".",
    ];
    let mut state = 0x5eed_u64;
    let mut next = move || {
        // SplitMix64: a fixed sequence, no dependency.
        state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    };
    let mut accepted = 0;
    for case in 0..100_000_u64 {
        let spec = &specs[(case % 3) as usize];
        let mut lines: Vec<&str> = spec.lines().collect();
        let mut text = String::new();
        match next() % 4 {
            0 => {
                let i = (next() % lines.len() as u64) as usize;
                lines.remove(i);
            }
            1 => {
                let i = (next() % lines.len() as u64) as usize;
                lines.insert(i, lines[(next() % lines.len() as u64) as usize]);
            }
            2 => {
                let (i, j) = (next() as usize % lines.len(), next() as usize % lines.len());
                lines.swap(i, j);
            }
            _ => {}
        }
        for line in &lines {
            text.push_str(line);
            text.push('\n');
        }
        for _ in 0..next() % 3 {
            let mut at = (next() % (text.len() as u64 + 1)) as usize;
            while !text.is_char_boundary(at) {
                at -= 1;
            }
            if next() % 4 == 0 {
                text.truncate(at);
            } else {
                text.insert_str(at, punct[(next() % punct.len() as u64) as usize]);
            }
        }
        let outcome = std::panic::catch_unwind(|| rafail_spec::parse_spec("mutated.toml", &text));
        match outcome {
            Ok(Ok(_)) => accepted += 1,
            Ok(Err(errors)) => {
                for e in errors.iter().map(ToString::to_string) {
                    assert!(
                        !e.chars().any(|c| c.is_control() && c != '\n'),
                        "case {case}: raw control character in {e:?}"
                    );
                }
            }
            Err(_) => panic!("case {case}: the parser panicked on:\n{text}"),
        }
    }
    assert!(
        accepted > 1000,
        "harmless mutations still parse: {accepted}"
    );
}
