//! A set of specs: loading a spec directory, checks across files, the task selection, and the
//! whole compile step that `build.rs` runs.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use crate::codegen::render_tables;
use crate::error::{CompileError, SpecError};
use crate::model::TaskSpec;
use crate::parse::parse_spec;
use crate::read::read_spec;

/// Output of [`compile_dir`].
#[derive(Debug)]
pub struct Compiled {
    /// The selected tasks, in spec file order.
    pub specs: Vec<TaskSpec>,
    /// Names of every task in the directory, selected or not.
    pub all_tasks: Vec<String>,
    /// Every spec file read (for `cargo::rerun-if-changed`).
    pub files: Vec<PathBuf>,
    /// Rust source of the selected tasks' tables.
    pub source: String,
}

/// Parses every source (`(shown path, contents)`) and checks the set: all errors of all files,
/// plus task names defined twice.
pub fn parse_sources(sources: &[(String, String)]) -> Result<Vec<TaskSpec>, Vec<SpecError>> {
    let mut specs = Vec::new();
    let mut errors = Vec::new();
    for (file, contents) in sources {
        match parse_spec(file, contents) {
            Ok(spec) => specs.push(spec),
            Err(mut file_errors) => errors.append(&mut file_errors),
        }
    }
    let mut first: HashMap<&str, &TaskSpec> = HashMap::new();
    for spec in &specs {
        if let Some(earlier) = first.get(spec.name.as_str()) {
            errors.push(SpecError {
                file: spec.file.clone(),
                line: spec.name_line,
                field: "task.name".into(),
                message: format!(
                    "task `{}` is already defined in {}:{}",
                    spec.name, earlier.file, earlier.name_line
                ),
                help: "give every spec file its own task name".into(),
            });
        } else {
            first.insert(&spec.name, spec);
        }
    }
    if errors.is_empty() {
        Ok(specs)
    } else {
        Err(errors)
    }
}

/// The `*.toml` files directly in `dir`, sorted by file name.
pub fn spec_files(dir: &Path, shown_dir: &str) -> Result<Vec<PathBuf>, CompileError> {
    let entries = std::fs::read_dir(dir).map_err(|e| CompileError::Io {
        path: shown_dir.to_owned(),
        message: e.to_string(),
    })?;
    let mut files = Vec::new();
    for entry in entries {
        let path = entry
            .map_err(|e| CompileError::Io {
                path: shown_dir.to_owned(),
                message: e.to_string(),
            })?
            .path();
        if path.is_file() && path.extension().is_some_and(|ext| ext == "toml") {
            files.push(path);
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(CompileError::NoSpecs {
            dir: shown_dir.to_owned(),
        });
    }
    Ok(files)
}

/// Keeps the tasks named in `selection` (comma-separated; `None` or blank keeps all), in spec
/// file order. `source` names where the selection came from, for the error message.
pub fn select(
    specs: Vec<TaskSpec>,
    selection: Option<&str>,
    source: &str,
) -> Result<Vec<TaskSpec>, CompileError> {
    let wanted: Vec<&str> = selection
        .unwrap_or("")
        .split(',')
        .map(str::trim)
        .filter(|name| !name.is_empty())
        .collect();
    if wanted.is_empty() {
        return Ok(specs);
    }
    // Sets, so that a long selection against many specs stays linear.
    let defined: HashSet<&str> = specs.iter().map(|s| s.name.as_str()).collect();
    if let Some(unknown) = wanted.iter().find(|name| !defined.contains(**name)) {
        return Err(CompileError::UnknownTask {
            source: source.to_owned(),
            name: (*unknown).to_owned(),
            available: specs.iter().map(|s| s.name.clone()).collect(),
        });
    }
    let wanted: HashSet<&str> = wanted.into_iter().collect();
    Ok(specs
        .into_iter()
        .filter(|spec| wanted.contains(spec.name.as_str()))
        .collect())
}

/// Reads the spec directory, validates every spec, applies the selection and renders the
/// tables. Paths in messages are shown relative to `shown_root` when they lie under it.
pub fn compile_dir(
    dir: &Path,
    shown_root: &Path,
    selection: Option<&str>,
    selection_source: &str,
) -> Result<Compiled, CompileError> {
    let shown = |path: &Path| {
        path.strip_prefix(shown_root)
            .unwrap_or(path)
            .display()
            .to_string()
    };
    let shown_dir = shown(dir);
    let files = spec_files(dir, &shown_dir)?;
    let mut sources = Vec::with_capacity(files.len());
    for file in &files {
        let contents = read_spec(file, &shown(file))?;
        sources.push((shown(file), contents));
    }
    let specs = parse_sources(&sources).map_err(CompileError::Spec)?;
    let all_tasks = specs.iter().map(|s| s.name.clone()).collect();
    let specs = select(specs, selection, selection_source)?;
    let source = render_tables(&specs, &shown_dir);
    Ok(Compiled {
        specs,
        all_tasks,
        files,
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(name: &str) -> String {
        format!(
            "[task]\nname = \"{name}\"\ndescription = \"d\"\n[[entities]]\nname = \"a\"\nprompt = \"a\"\nkind = \"robot_part\"\n[[entities]]\nname = \"b\"\nprompt = \"b\"\nkind = \"environment\"\n"
        )
    }

    #[test]
    fn a_task_defined_twice_is_an_error_on_the_second_file() {
        let sources = vec![
            ("one.toml".to_owned(), spec("same")),
            ("two.toml".to_owned(), spec("same")),
        ];
        let errors = parse_sources(&sources).unwrap_err();
        assert_eq!(errors.len(), 1);
        assert_eq!(
            errors[0].to_string(),
            "two.toml:2: task.name: task `same` is already defined in one.toml:2; help: give every spec file its own task name"
        );
    }

    #[test]
    fn selection_keeps_file_order_and_rejects_unknown_names() {
        let sources = vec![
            ("a.toml".to_owned(), spec("alpha")),
            ("b.toml".to_owned(), spec("beta")),
            ("c.toml".to_owned(), spec("gamma")),
        ];
        let specs = parse_sources(&sources).unwrap();
        let picked = select(specs.clone(), Some(" gamma, alpha ,"), "RAFAIL_TASKS").unwrap();
        let names: Vec<&str> = picked.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["alpha", "gamma"]);
        assert_eq!(
            select(specs.clone(), Some(""), "RAFAIL_TASKS")
                .unwrap()
                .len(),
            3
        );
        let error = select(specs, Some("alpha,delta"), "RAFAIL_TASKS").unwrap_err();
        assert_eq!(
            error.to_string(),
            "RAFAIL_TASKS: no spec defines task `delta`; help: choose from alpha, beta, gamma (comma-separated), or unset RAFAIL_TASKS to build every task"
        );
    }

    #[test]
    fn rendered_tables_hold_only_the_selected_tasks() {
        let sources = vec![
            ("a.toml".to_owned(), spec("alpha")),
            ("b.toml".to_owned(), spec("beta")),
        ];
        let specs = select(
            parse_sources(&sources).unwrap(),
            Some("beta"),
            "RAFAIL_TASKS",
        )
        .unwrap();
        let source = render_tables(&specs, "specs");
        assert!(source.contains("pub mod beta {"));
        assert!(!source.contains("mod alpha") && !source.contains("\"alpha\""));
        assert!(source.contains(
            "pub static TASKS: [&crate::runtime::tables::TaskTable; 1] = [&beta::TASK];"
        ));
    }

    #[test]
    fn paths_with_control_characters_cannot_end_a_generated_comment() {
        let file = "a\npub fn injected() {}\n.toml".to_owned();
        let specs = parse_sources(&[(file, spec("alpha"))]).unwrap();
        let source = render_tables(&specs, "dir\r\nfn also() {}");
        assert!(!source.contains("\npub fn injected") && !source.contains("\nfn also"));
        assert!(source.contains("from `a\\npub fn injected() {}\\n.toml`"));
        assert!(source.contains("from dir\\r\\nfn also() {};"));
    }
}
