//! Parsing and validation of one spec file.
//!
//! Two passes: serde reads the TOML into raw structs whose values keep their byte spans
//! (`toml::Spanned`), then [`Checker`] applies every rule of `task-specs/README.md` and collects
//! all violations (not just the first), each with the line of the offending value. Serde's own
//! errors (unknown field, missing field, wrong type) get their field path from the parsed
//! document tree, so they read like the rule violations.
//!
//! Input is hostile: a list over its engine limit (entities, relationships, layer widths) is
//! one error and its items are not checked, so the work and the number of errors are bounded
//! by the limits, never by the file; text from the file is echoed escaped and shortened
//! ([`echo`]).

use std::collections::HashMap;
use std::ops::Range;

use firmware_like_runtime::limits;
use firmware_like_runtime::tables::{CalibrationRule, Combine, EntityKind, GateMode};
use serde::Deserialize;
use toml::Spanned;
use toml::de::{DeTable, DeValue};

use crate::error::{SpecError, echo, echo_at_most, line_of};
use crate::model::{
    BudgetLines, BudgetSpec, DetectionSpec, EntitySpec, RelationshipSpec, TaskSpec, TrainingSpec,
    defaults,
};

type Span = Range<usize>;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSpec {
    task: Spanned<RawTask>,
    entities: Spanned<Vec<Spanned<RawEntity>>>,
    relationships: Option<Spanned<Vec<Spanned<RawRelationship>>>>,
    budget: Option<Spanned<RawBudget>>,
    detection: Option<Spanned<RawDetection>>,
    training: Option<Spanned<RawTraining>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTask {
    name: Spanned<String>,
    description: Spanned<String>,
    rate_hz: Option<Spanned<f64>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawEntity {
    name: Spanned<String>,
    prompt: Spanned<String>,
    kind: Spanned<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRelationship {
    a: Spanned<String>,
    b: Spanned<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBudget {
    points_per_entity: Option<Spanned<usize>>,
    min_points_per_entity: Option<Spanned<usize>>,
    observation_points: Option<Spanned<usize>>,
    knn_k: Option<Spanned<usize>>,
    encoder_widths: Option<Spanned<Vec<Spanned<usize>>>>,
    shared_width: Option<Spanned<usize>>,
    latent_dim: Option<Spanned<usize>>,
    rnd_widths: Option<Spanned<Vec<Spanned<usize>>>>,
    rnd_output_dim: Option<Spanned<usize>>,
    film_width: Option<Spanned<usize>>,
    aux_widths: Option<Spanned<Vec<Spanned<usize>>>>,
    deadline_ms: Option<Spanned<f64>>,
    deadline_margin: Option<Spanned<f64>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDetection {
    theta_imp: Option<Spanned<f64>>,
    alpha: Option<Spanned<f64>>,
    gate_mode: Option<Spanned<String>>,
    persistence_ticks: Option<Spanned<i64>>,
    evidence_ticks: Option<Spanned<i64>>,
    monotone_progress: Option<Spanned<bool>>,
    progress_regression: Option<Spanned<bool>>,
    calibration: Option<Spanned<String>>,
    combine: Option<Spanned<String>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTraining {
    progress_tolerance: Option<Spanned<f64>>,
}

/// Names a task or entity may not take: Rust keywords (task names become module names) and the
/// items the generated `rafail` crate defines beside the task modules.
const RESERVED_NAMES: &[&str] = &[
    "abstract", "as", "async", "await", "become", "box", "break", "const", "continue", "crate",
    "do", "dyn", "else", "enum", "extern", "false", "final", "fn", "for", "gen", "if", "impl",
    "in", "let", "loop", "macro", "match", "mod", "move", "mut", "override", "priv", "pub", "ref",
    "return", "self", "static", "struct", "super", "trait", "true", "try", "type", "typeof",
    "unsafe", "unsized", "use", "virtual", "where", "while", "yield", "runtime", "compiled",
    "tables", "limits", "core", "std", "alloc",
];

/// Parses and validates one spec. `file` is the path shown in messages.
pub fn parse_spec(file: &str, input: &str) -> Result<TaskSpec, Vec<SpecError>> {
    let raw: RawSpec =
        toml::from_str(input).map_err(|error| vec![serde_error(file, input, &error)])?;
    let mut checker = Checker {
        file,
        input,
        errors: Vec::new(),
    };
    let spec = checker.check(raw);
    if checker.errors.is_empty() {
        Ok(spec)
    } else {
        Err(checker.errors)
    }
}

struct Checker<'a> {
    file: &'a str,
    input: &'a str,
    errors: Vec<SpecError>,
}

impl Checker<'_> {
    fn error(&mut self, span: &Span, field: impl Into<String>, message: String, help: String) {
        self.errors.push(SpecError {
            file: self.file.to_owned(),
            line: line_of(self.input, span.start),
            field: field.into(),
            message,
            help,
        });
    }

    fn check(&mut self, raw: RawSpec) -> TaskSpec {
        let task_span = raw.task.span();
        let task = raw.task.into_inner();
        self.check_name(&task.name, "task.name");
        let description = task.description.get_ref().trim();
        let description_control = control_char(description, &['\n', '\t']);
        if description.is_empty() {
            self.error(
                &task.description.span(),
                "task.description",
                "is empty".into(),
                "describe the task, its start and goal states in a sentence or two".into(),
            );
        } else if description.len() > limits::MAX_DESCRIPTION_LEN {
            self.error(
                &task.description.span(),
                "task.description",
                format!("is {} bytes long", description.len()),
                format!(
                    "shorten it to at most {} bytes",
                    limits::MAX_DESCRIPTION_LEN
                ),
            );
        } else if let Some(c) = description_control {
            // `rafail tasks` prints it and the generated tables hold it in a doc comment.
            self.error(
                &task.description.span(),
                "task.description",
                format!(
                    "holds the control character `{}`; a description is plain text, with newlines and tabs at most",
                    c.escape_debug()
                ),
                "remove it".into(),
            );
        }
        let rate_hz = task
            .rate_hz
            .as_ref()
            .map_or(defaults::RATE_HZ, |r| *r.get_ref());
        let rate_span = task
            .rate_hz
            .as_ref()
            .map_or(task_span.clone(), Spanned::span);
        let rate_ok =
            rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= f64::from(limits::MAX_RATE_HZ);
        if !rate_ok {
            let message = if rate_hz.is_finite() && rate_hz > 0.0 {
                format!(
                    "is {rate_hz} Hz, over the engine limit of {} Hz",
                    limits::MAX_RATE_HZ
                )
            } else {
                format!("is {rate_hz}; the control rate must be a positive number of Hz")
            };
            self.error(
                &rate_span,
                "task.rate_hz",
                message,
                "set the rate the policy runs at, e.g. `rate_hz = 10.0` as in the paper".into(),
            );
        }

        let entities = self.check_entities(&raw.entities);
        let relationships = match (&raw.relationships, &entities) {
            (Some(list), Some(entities)) => self.check_relationships(list, entities),
            (Some(list), None) => {
                self.relationship_count(list);
                Vec::new()
            }
            (None, Some(entities)) => all_pairs(entities),
            (None, None) => Vec::new(),
        };
        // Over the entity limit: an error is reported, the rest sees no entity.
        let entities = entities.unwrap_or_default();
        let budget_fallback = raw.budget.as_ref().map_or(task_span.clone(), Spanned::span);
        let budget = self.check_budget(
            raw.budget.map(Spanned::into_inner),
            &budget_fallback,
            entities.len(),
            rate_ok.then_some((rate_hz, rate_span)),
        );
        let detection = self.check_detection(raw.detection.map(Spanned::into_inner));
        let training = self.check_training(raw.training.map(Spanned::into_inner));

        TaskSpec {
            file: self.file.to_owned(),
            name_line: line_of(self.input, task.name.span().start),
            name: task.name.into_inner(),
            description: description.to_owned(),
            rate_hz,
            entities,
            relationships,
            budget,
            detection,
            training,
        }
    }

    fn check_name(&mut self, name: &Spanned<String>, field: &str) -> bool {
        let span = name.span();
        let name = name.get_ref();
        let valid_chars = name.starts_with(|c: char| c.is_ascii_lowercase())
            && name
                .chars()
                .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_');
        if name.is_empty() {
            self.error(
                &span,
                field,
                "is empty".into(),
                "give it a name of lowercase letters, digits and `_`".into(),
            );
        } else if !valid_chars {
            self.error(
                &span,
                field,
                format!(
                    "`{}` is not a valid name: names start with a lowercase letter and hold only lowercase letters, digits and `_`",
                    echo(name)
                ),
                format!("rename it, for example to `{}`", suggest_identifier(name)),
            );
        } else if name.len() > limits::MAX_NAME_LEN {
            self.error(
                &span,
                field,
                format!("`{}` is {} bytes long", echo(name), name.len()),
                format!("shorten it to at most {} bytes", limits::MAX_NAME_LEN),
            );
        } else if RESERVED_NAMES.contains(&name.as_str()) {
            self.error(
                &span,
                field,
                format!("`{name}` is reserved (a Rust keyword or a name the generated crate uses)"),
                format!("choose another name, for example `{name}_1`"),
            );
        } else {
            return true;
        }
        false
    }

    /// The entities, or `None` when there are more than the engine holds (then only that is
    /// reported: nothing quadratic in the count, such as all pairs, is ever built).
    fn check_entities(
        &mut self,
        list: &Spanned<Vec<Spanned<RawEntity>>>,
    ) -> Option<Vec<EntitySpec>> {
        let count = list.get_ref().len();
        if count < 2 {
            self.error(
                &list.span(),
                "entities",
                format!("declares {count} entity; a relationship needs two"),
                "declare at least two `[[entities]]` tables (for example the gripper and the object it handles)".into(),
            );
        } else if count > limits::MAX_ENTITIES {
            self.error(
                &list.span(),
                "entities",
                format!(
                    "declares {count} entities, over the engine limit of {}",
                    limits::MAX_ENTITIES
                ),
                format!(
                    "keep the {} entities the task depends on; distractors stay background",
                    limits::MAX_ENTITIES
                ),
            );
            return None;
        }
        let mut first_line: HashMap<String, usize> = HashMap::new();
        let mut entities = Vec::with_capacity(count);
        for (index, entity) in list.get_ref().iter().enumerate() {
            let entity = entity.get_ref();
            let field = format!("entities[{index}]");
            let name = entity.name.get_ref();
            if self.check_name(&entity.name, &format!("{field}.name")) {
                let line = line_of(self.input, entity.name.span().start);
                if let Some(first) = first_line.get(name) {
                    self.error(
                        &entity.name.span(),
                        format!("{field}.name"),
                        format!("duplicate entity name `{name}` (first declared on line {first})"),
                        "rename one of them; entity names must be unique in a task".into(),
                    );
                } else {
                    first_line.insert(name.clone(), line);
                }
            }
            let prompt = entity.prompt.get_ref().trim();
            if prompt.is_empty() {
                self.error(
                    &entity.prompt.span(),
                    format!("{field}.prompt"),
                    "is empty".into(),
                    format!("write the text prompt the segmenter uses to find `{}`, e.g. \"small white bowl\"", echo(name)),
                );
            } else if prompt.len() > limits::MAX_PROMPT_LEN {
                self.error(
                    &entity.prompt.span(),
                    format!("{field}.prompt"),
                    format!("is {} bytes long", prompt.len()),
                    format!("shorten it to at most {} bytes", limits::MAX_PROMPT_LEN),
                );
            } else if let Some(c) = control_char(prompt, &['\t']) {
                // `rafail tasks` prints it; the segmenter takes one line of text.
                self.error(
                    &entity.prompt.span(),
                    format!("{field}.prompt"),
                    format!(
                        "holds the control character `{}`; a prompt is one line of plain text, with tabs at most",
                        c.escape_debug()
                    ),
                    "remove it".into(),
                );
            }
            let kind = EntityKind::from_name(entity.kind.get_ref());
            if kind.is_none() {
                self.error(
                    &entity.kind.span(),
                    format!("{field}.kind"),
                    format!("unknown entity kind `{}`", echo(entity.kind.get_ref())),
                    format!(
                        "use one of {}",
                        spellings(EntityKind::ALL.map(EntityKind::as_str))
                    ),
                );
            }
            entities.push(EntitySpec {
                name: name.clone(),
                prompt: prompt.to_owned(),
                kind: kind.unwrap_or(EntityKind::MovableObject),
            });
        }
        Some(entities)
    }

    /// Reports a list of more relationships than the engine holds; `false` then.
    fn relationship_count(&mut self, list: &Spanned<Vec<Spanned<RawRelationship>>>) -> bool {
        let count = list.get_ref().len();
        if count <= limits::MAX_RELATIONSHIPS {
            return true;
        }
        self.error(
            &list.span(),
            "relationships",
            format!(
                "lists {count} relationships, over the engine limit of {} (firmware_like_runtime::limits::MAX_RELATIONSHIPS, every pair of {} entities)",
                limits::MAX_RELATIONSHIPS,
                limits::MAX_ENTITIES
            ),
            "list each pair the task depends on once, or remove `relationships` to use every unique entity pair".into(),
        );
        false
    }

    fn check_relationships(
        &mut self,
        list: &Spanned<Vec<Spanned<RawRelationship>>>,
        entities: &[EntitySpec],
    ) -> Vec<RelationshipSpec> {
        if !self.relationship_count(list) {
            return Vec::new();
        }
        if list.get_ref().is_empty() {
            self.error(
                &list.span(),
                "relationships",
                "is an empty list".into(),
                "list at least one pair, or remove `relationships` to use every unique entity pair"
                    .into(),
            );
        }
        let mut first_line: HashMap<(usize, usize), usize> = HashMap::new();
        let mut relationships = Vec::new();
        for (index, rel) in list.get_ref().iter().enumerate() {
            let line = line_of(self.input, rel.span().start);
            let rel = rel.get_ref();
            let field = format!("relationships[{index}]");
            let a = self.resolve_entity(&rel.a, &format!("{field}.a"), entities);
            let b = self.resolve_entity(&rel.b, &format!("{field}.b"), entities);
            let (Some(a), Some(b)) = (a, b) else { continue };
            if a == b {
                self.error(
                    &rel.b.span(),
                    format!("{field}.b"),
                    format!("relates `{}` with itself", echo(&entities[a].name)),
                    "a relationship pairs two different entities; name another entity in `b`"
                        .into(),
                );
                continue;
            }
            let key = (a.min(b), a.max(b));
            if let Some(first) = first_line.get(&key) {
                self.error(
                    &rel.a.span(),
                    field.clone(),
                    format!(
                        "pairs `{}` and `{}` again (first listed on line {first}); relationships are unordered pairs",
                        echo(&entities[a].name),
                        echo(&entities[b].name)
                    ),
                    "remove the repeated relationship".into(),
                );
                continue;
            }
            first_line.insert(key, line);
            relationships.push(RelationshipSpec {
                name: format!("{}-{}", entities[a].name, entities[b].name),
                a,
                b,
            });
        }
        relationships
    }

    fn resolve_entity(
        &mut self,
        name: &Spanned<String>,
        field: &str,
        entities: &[EntitySpec],
    ) -> Option<usize> {
        let wanted = name.get_ref();
        if let Some(index) = entities.iter().position(|e| &e.name == wanted) {
            return Some(index);
        }
        let declared: Vec<&str> = entities.iter().map(|e| e.name.as_str()).collect();
        let hint = closest(wanted, &declared)
            .map(|best| format!("did you mean `{}`? ", echo(best)))
            .unwrap_or_default();
        let wanted = echo(wanted);
        self.error(
            &name.span(),
            field,
            format!("unknown entity `{wanted}`"),
            format!(
                "{hint}name one of the declared entities ({}) or declare `{wanted}` in an `[[entities]]` table",
                declared.iter().map(|name| echo(name)).collect::<Vec<_>>().join(", ")
            ),
        );
        None
    }

    fn size(
        &mut self,
        value: &Option<Spanned<usize>>,
        field: &str,
        default: usize,
        max: usize,
        limit: &str,
    ) -> usize {
        let Some(value) = value else { return default };
        let (span, n) = (value.span(), *value.get_ref());
        if n == 0 {
            self.error(
                &span,
                field,
                "is 0; every budget size must be positive".into(),
                format!("set a positive size (the default is {default})"),
            );
        } else if n > max {
            self.error(
                &span,
                field,
                format!("is {n}, over the engine limit of {max} (firmware_like_runtime::limits::{limit})"),
                format!("lower it to at most {max}"),
            );
        }
        n
    }

    fn widths(
        &mut self,
        value: &Option<Spanned<Vec<Spanned<usize>>>>,
        field: &str,
        default: &[usize],
        max_layers: usize,
        limit: &str,
    ) -> Vec<usize> {
        let Some(list) = value else {
            return default.to_vec();
        };
        if list.get_ref().is_empty() {
            self.error(
                &list.span(),
                field,
                "is an empty list; a network needs at least one layer".into(),
                format!("list the layer widths, e.g. {default:?}"),
            );
        } else if list.get_ref().len() > max_layers {
            self.error(
                &list.span(),
                field,
                format!(
                    "lists {} layers, over the engine limit of {max_layers} (firmware_like_runtime::limits::{limit})",
                    list.get_ref().len()
                ),
                format!("use at most {max_layers} layers"),
            );
            // One error for the list, none per width: the count is the file's, not bounded.
            return default.to_vec();
        }
        list.get_ref()
            .iter()
            .enumerate()
            .map(|(i, width)| {
                self.size(
                    &Some(width.clone()),
                    &format!("{field}[{i}]"),
                    default.first().copied().unwrap_or(64),
                    limits::MAX_WIDTH,
                    "MAX_WIDTH",
                )
            })
            .collect()
    }

    fn check_budget(
        &mut self,
        raw: Option<RawBudget>,
        fallback: &Span,
        entity_count: usize,
        rate: Option<(f64, Span)>,
    ) -> BudgetSpec {
        let raw = raw.unwrap_or(RawBudget {
            points_per_entity: None,
            min_points_per_entity: None,
            observation_points: None,
            knn_k: None,
            encoder_widths: None,
            shared_width: None,
            latent_dim: None,
            rnd_widths: None,
            rnd_output_dim: None,
            film_width: None,
            aux_widths: None,
            deadline_ms: None,
            deadline_margin: None,
        });
        let span_of = |value: Option<Span>| value.unwrap_or_else(|| fallback.clone());

        let points_per_entity = self.size(
            &raw.points_per_entity,
            "budget.points_per_entity",
            defaults::POINTS_PER_ENTITY,
            limits::MAX_POINTS_PER_ENTITY,
            "MAX_POINTS_PER_ENTITY",
        );
        let min_points_per_entity = self.size(
            &raw.min_points_per_entity,
            "budget.min_points_per_entity",
            defaults::MIN_POINTS_PER_ENTITY.min(points_per_entity.max(1)),
            limits::MAX_POINTS_PER_ENTITY,
            "MAX_POINTS_PER_ENTITY",
        );
        if points_per_entity > 0 && min_points_per_entity > points_per_entity {
            self.error(
                &span_of(raw.min_points_per_entity.as_ref().map(Spanned::span)),
                "budget.min_points_per_entity",
                format!("is {min_points_per_entity}, more than points_per_entity ({points_per_entity})"),
                "an entity is sampled to points_per_entity points; lower min_points_per_entity to at most that".into(),
            );
        }
        let observation_points = self.size(
            &raw.observation_points,
            "budget.observation_points",
            defaults::OBSERVATION_POINTS,
            limits::MAX_OBSERVATION_POINTS,
            "MAX_OBSERVATION_POINTS",
        );
        let needed = entity_count * min_points_per_entity;
        if observation_points > 0 && observation_points < needed {
            self.error(
                &span_of(raw.observation_points.as_ref().map(Spanned::span)),
                "budget.observation_points",
                format!(
                    "is {observation_points}, fewer than {entity_count} entities x min_points_per_entity {min_points_per_entity} = {needed}, so some entity could never be observed"
                ),
                format!("raise observation_points to at least {needed} or lower min_points_per_entity"),
            );
        }
        let knn_k = self.size(
            &raw.knn_k,
            "budget.knn_k",
            defaults::KNN_K,
            limits::MAX_KNN_K,
            "MAX_KNN_K",
        );
        let points_per_pair = 2 * points_per_entity;
        if points_per_entity > 0
            && knn_k > 0
            && knn_k <= limits::MAX_KNN_K
            && knn_k >= points_per_pair
        {
            self.error(
                &span_of(raw.knn_k.as_ref().map(Spanned::span)),
                "budget.knn_k",
                format!("is {knn_k}, not below the {points_per_pair} points of a pair cloud (2 x points_per_entity)"),
                format!("lower knn_k to at most {} or raise points_per_entity", points_per_pair - 1),
            );
        }
        let encoder_widths = self.widths(
            &raw.encoder_widths,
            "budget.encoder_widths",
            &defaults::ENCODER_WIDTHS,
            limits::MAX_ENCODER_LAYERS,
            "MAX_ENCODER_LAYERS",
        );
        let shared_width = self.size(
            &raw.shared_width,
            "budget.shared_width",
            defaults::SHARED_WIDTH,
            limits::MAX_WIDTH,
            "MAX_WIDTH",
        );
        let latent_dim = self.size(
            &raw.latent_dim,
            "budget.latent_dim",
            defaults::LATENT_DIM,
            limits::MAX_LATENT,
            "MAX_LATENT",
        );
        let rnd_widths = self.widths(
            &raw.rnd_widths,
            "budget.rnd_widths",
            &defaults::RND_WIDTHS,
            limits::MAX_MLP_LAYERS,
            "MAX_MLP_LAYERS",
        );
        let rnd_output_dim = self.size(
            &raw.rnd_output_dim,
            "budget.rnd_output_dim",
            defaults::RND_OUTPUT_DIM,
            limits::MAX_WIDTH,
            "MAX_WIDTH",
        );
        let film_width = self.size(
            &raw.film_width,
            "budget.film_width",
            defaults::FILM_WIDTH,
            limits::MAX_WIDTH,
            "MAX_WIDTH",
        );
        let aux_widths = self.widths(
            &raw.aux_widths,
            "budget.aux_widths",
            &defaults::AUX_WIDTHS,
            limits::MAX_MLP_LAYERS,
            "MAX_MLP_LAYERS",
        );

        let deadline_ms = raw
            .deadline_ms
            .as_ref()
            .map_or(defaults::DEADLINE_MS, |d| *d.get_ref());
        let deadline_span = raw.deadline_ms.as_ref().map(Spanned::span);
        if !(deadline_ms.is_finite()
            && deadline_ms > 0.0
            && crate::model::ms_to_ns(deadline_ms) > 0)
        {
            self.error(
                &span_of(deadline_span),
                "budget.deadline_ms",
                format!("is {deadline_ms}; the per-tick deadline must be a positive number of milliseconds"),
                format!("set the compute time one tick may take, e.g. {}", defaults::DEADLINE_MS),
            );
        } else if let Some((rate_hz, rate_span)) = rate {
            let period_ms = 1000.0 / rate_hz;
            if deadline_ms > period_ms {
                let written = if deadline_span.is_some() {
                    ""
                } else {
                    " (the default)"
                };
                let span = deadline_span.unwrap_or(rate_span);
                self.error(
                    &span,
                    "budget.deadline_ms",
                    format!(
                        "is {deadline_ms} ms{written}, longer than the {period_ms} ms control period at rate_hz = {rate_hz}"
                    ),
                    format!("set budget.deadline_ms to at most {period_ms} or lower task.rate_hz"),
                );
            }
        }

        let deadline_margin = raw
            .deadline_margin
            .as_ref()
            .map_or(defaults::DEADLINE_MARGIN, |m| *m.get_ref());
        if let Some(margin) = &raw.deadline_margin
            && !(0.0..1.0).contains(margin.get_ref())
        {
            self.error(
                &margin.span(),
                "budget.deadline_margin",
                format!(
                    "is {}; the share of the deadline a predicted worst tick must leave free lies in [0, 1)",
                    margin.get_ref()
                ),
                format!("for example {}", defaults::DEADLINE_MARGIN),
            );
        }
        let line = |value: Option<Span>| value.map(|span| line_of(self.input, span.start));
        let lines = BudgetLines {
            points_per_entity: line(raw.points_per_entity.as_ref().map(Spanned::span)),
            deadline_ms: line(raw.deadline_ms.as_ref().map(Spanned::span)),
            deadline_margin: line(raw.deadline_margin.as_ref().map(Spanned::span)),
        };

        BudgetSpec {
            points_per_entity,
            min_points_per_entity,
            observation_points,
            knn_k,
            encoder_widths,
            shared_width,
            latent_dim,
            rnd_widths,
            rnd_output_dim,
            film_width,
            aux_widths,
            deadline_ms,
            deadline_margin,
            lines,
        }
    }

    fn unit_interval(
        &mut self,
        value: &Option<Spanned<f64>>,
        field: &str,
        default: f64,
        help: &str,
    ) -> f64 {
        let Some(value) = value else { return default };
        let x = *value.get_ref();
        if !(x > 0.0 && x < 1.0) {
            self.error(
                &value.span(),
                field,
                format!("is {x}; it must lie strictly between 0 and 1"),
                help.into(),
            );
        }
        x
    }

    fn check_detection(&mut self, raw: Option<RawDetection>) -> DetectionSpec {
        let raw = raw.unwrap_or(RawDetection {
            theta_imp: None,
            alpha: None,
            gate_mode: None,
            persistence_ticks: None,
            evidence_ticks: None,
            monotone_progress: None,
            progress_regression: None,
            calibration: None,
            combine: None,
        });
        let theta_imp = self.unit_interval(
            &raw.theta_imp,
            "detection.theta_imp",
            defaults::THETA_IMP,
            "0.5 is the paper's gate; for the no-gate ablation set gate_mode = \"none\" instead of theta_imp = 0",
        );
        let alpha = self.unit_interval(
            &raw.alpha,
            "detection.alpha",
            defaults::ALPHA,
            "alpha is the tolerated false-alarm rate on successful episodes, e.g. 0.1",
        );
        let gate_mode = match &raw.gate_mode {
            None => GateMode::Gate,
            Some(mode) => GateMode::from_name(mode.get_ref()).unwrap_or_else(|| {
                self.error(
                    &mode.span(),
                    "detection.gate_mode",
                    format!("unknown gate mode `{}`", echo(mode.get_ref())),
                    format!(
                        "use one of {}",
                        spellings(GateMode::ALL.map(GateMode::as_str))
                    ),
                );
                GateMode::Gate
            }),
        };
        let persistence_ticks = self.ticks(
            &raw.persistence_ticks,
            "detection.persistence_ticks",
            (defaults::PERSISTENCE_TICKS, limits::MAX_PERSISTENCE_TICKS),
            "MAX_PERSISTENCE_TICKS",
            "1 fires on the first tick over the threshold (the paper's rule); \
             3 at 10 Hz needs 0.3 s of evidence",
        );
        let evidence_ticks = self.ticks(
            &raw.evidence_ticks,
            "detection.evidence_ticks",
            (defaults::EVIDENCE_TICKS, limits::MAX_EVIDENCE_TICKS),
            "MAX_EVIDENCE_TICKS",
            "1 compares each tick's gated score with the threshold (the paper's rule); \
             5 at 10 Hz averages it over about half a second",
        );
        let monotone_progress = raw
            .monotone_progress
            .map_or(defaults::MONOTONE_PROGRESS, Spanned::into_inner);
        let progress_regression = raw
            .progress_regression
            .as_ref()
            .map_or(defaults::PROGRESS_REGRESSION, |v| *v.get_ref());
        let calibration = match &raw.calibration {
            None => defaults::CALIBRATION,
            Some(rule) => CalibrationRule::from_name(rule.get_ref()).unwrap_or_else(|| {
                self.error(
                    &rule.span(),
                    "detection.calibration",
                    format!("unknown calibration rule `{}`", echo(rule.get_ref())),
                    format!(
                        "use one of {}: `relationship` bounds each relationship's false-alarm \
                         rate by alpha (the paper's rule), `detector` the whole detector's",
                        spellings(CalibrationRule::ALL.map(CalibrationRule::as_str))
                    ),
                );
                defaults::CALIBRATION
            }),
        };
        let combine = self.combine(&raw.combine, calibration);
        DetectionSpec {
            theta_imp,
            alpha,
            gate_mode,
            persistence_ticks,
            evidence_ticks,
            monotone_progress,
            progress_regression,
            calibration,
            combine,
        }
    }

    /// `detection.combine`; the summed rule needs the detector-level calibration's shared
    /// `theta` (the per-relationship rule has none to sum against).
    fn combine(&mut self, raw: &Option<Spanned<String>>, calibration: CalibrationRule) -> Combine {
        let Some(value) = raw else {
            return defaults::COMBINE;
        };
        let Some(combine) = Combine::from_name(value.get_ref()) else {
            self.error(
                &value.span(),
                "detection.combine",
                format!("unknown combination `{}`", echo(value.get_ref())),
                format!(
                    "use one of {}: `max` fires on one relationship over its threshold (the \
                     paper's rule), `sum` on the relationships' summed share of their thresholds",
                    spellings(Combine::ALL.map(Combine::as_str))
                ),
            );
            return defaults::COMBINE;
        };
        if combine == Combine::Sum && calibration == CalibrationRule::Relationship {
            self.error(
                &value.span(),
                "detection.combine",
                "`sum` adds each relationship's evidence over its threshold, which needs \
                 thresholds on one shared scale; `calibration = \"relationship\"` gives each \
                 relationship its own"
                    .into(),
                "set `calibration = \"detector\"`, or `combine = \"max\"`".into(),
            );
        }
        combine
    }

    /// A whole number of ticks from 1 to `max` (`(default, max)`), else an error at its span.
    fn ticks(
        &mut self,
        raw: &Option<Spanned<i64>>,
        key: &str,
        (default, max): (u16, u16),
        limit: &str,
        help: &str,
    ) -> u16 {
        let Some(value) = raw else {
            return default;
        };
        let n = *value.get_ref();
        match u16::try_from(n) {
            Ok(ticks) if (1..=max).contains(&ticks) => ticks,
            _ => {
                self.error(
                    &value.span(),
                    key,
                    format!(
                        "is {n}; it must be a whole number of ticks from 1 to {max} \
                         (firmware_like_runtime::limits::{limit})"
                    ),
                    help.into(),
                );
                default
            }
        }
    }

    fn check_training(&mut self, raw: Option<RawTraining>) -> TrainingSpec {
        let progress_tolerance = match raw.and_then(|r| r.progress_tolerance) {
            None => defaults::PROGRESS_TOLERANCE,
            Some(value) => {
                let x = *value.get_ref();
                if !(x > 0.0 && x <= 0.5) {
                    self.error(
                        &value.span(),
                        "training.progress_tolerance",
                        format!("is {x}; the progress-bin width must lie in (0, 0.5]"),
                        "0.1 splits progress 0..1 into ten bins; wider bins make more frames count as the same progress".into(),
                    );
                }
                x
            }
        };
        TrainingSpec { progress_tolerance }
    }
}

fn all_pairs(entities: &[EntitySpec]) -> Vec<RelationshipSpec> {
    let mut pairs = Vec::new();
    for a in 0..entities.len() {
        for b in a + 1..entities.len() {
            pairs.push(RelationshipSpec {
                name: format!("{}-{}", entities[a].name, entities[b].name),
                a,
                b,
            });
        }
    }
    pairs
}

fn spellings<const N: usize>(names: [&str; N]) -> String {
    names.map(|n| format!("`{n}`")).join(", ")
}

/// The first character of `text` that a terminal could act on (a control character or a
/// bidirectional override, [`is_unsafe`](crate::error::is_unsafe)) and not in `allowed`.
fn control_char(text: &str, allowed: &[char]) -> Option<char> {
    text.chars()
        .find(|&c| crate::error::is_unsafe(c) && !allowed.contains(&c))
}

/// A valid spelling close to `name`, at most `MAX_NAME_LEN` bytes (whatever `name`'s length).
fn suggest_identifier(name: &str) -> String {
    let mut out: String = name
        .trim()
        .chars()
        .take(limits::MAX_NAME_LEN)
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '_'
            }
        })
        .collect();
    if !out.starts_with(|c: char| c.is_ascii_lowercase()) {
        out.insert_str(0, "x_");
    }
    // ASCII only, so any byte is a character boundary.
    out.truncate(limits::MAX_NAME_LEN);
    out
}

/// The declared name closest to `wanted` by edit distance, if it is close enough to be a typo.
/// Names longer than a valid name are not compared: the distance is quadratic in the lengths.
fn closest<'a>(wanted: &str, declared: &[&'a str]) -> Option<&'a str> {
    if wanted.len() > limits::MAX_NAME_LEN {
        return None;
    }
    declared
        .iter()
        .filter(|name| name.len() <= limits::MAX_NAME_LEN)
        .map(|name| (edit_distance(wanted, name), *name))
        .filter(|(distance, name)| *distance <= (name.len().max(wanted.len()) / 3).max(2))
        .min_by_key(|(distance, _)| *distance)
        .map(|(_, name)| name)
}

fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut diagonal = row[0];
        row[0] = i + 1;
        for (j, cb) in b.iter().enumerate() {
            let substitution = diagonal + usize::from(ca != *cb);
            diagonal = row[j + 1];
            row[j + 1] = substitution.min(row[j] + 1).min(diagonal + 1);
        }
    }
    row[b.len()]
}

/// Most characters shown of a TOML parser message or field path: its longest own message, the
/// fields of `[budget]`, is about 300.
const MAX_SERDE_MESSAGE_CHARS: usize = 400;

/// Turns a serde/TOML error into a [`SpecError`] with the field path of the offending value.
pub(crate) fn serde_error(file: &str, input: &str, error: &toml::de::Error) -> SpecError {
    // The parser's messages quote keys and values of the file.
    let message = echo_at_most(error.message().trim(), MAX_SERDE_MESSAGE_CHARS);
    let offset = error.span().map_or(0, |span| span.start);
    let line = line_of(input, offset);
    let Ok(document) = DeTable::parse(input) else {
        return SpecError {
            file: file.to_owned(),
            line,
            field: "TOML syntax".into(),
            message,
            help: "fix the TOML at this line (strings need quotes, tables need [brackets]); see task-specs/README.md".into(),
        };
    };
    let mut path = path_at(document.get_ref(), offset).unwrap_or_default();
    let missing = backticked_after(&message, "missing field");
    if let Some(missing) = missing {
        if !path.is_empty() {
            path.push('.');
        }
        path.push_str(missing);
    }
    let field = if path.is_empty() {
        "(top level)".to_owned()
    } else {
        echo_at_most(&path, MAX_SERDE_MESSAGE_CHARS)
    };
    let help = if message.starts_with("unknown field") {
        "remove the field or correct its spelling; task-specs/README.md lists every field"
            .to_owned()
    } else if missing.is_some() {
        "add the field; task-specs/README.md says what it holds".to_owned()
    } else {
        "give the value the type task-specs/README.md documents for this field".to_owned()
    };
    SpecError {
        file: file.to_owned(),
        line,
        field,
        message,
        help,
    }
}

fn backticked_after<'m>(message: &'m str, prefix: &str) -> Option<&'m str> {
    let rest = message.strip_prefix(prefix)?.trim_start();
    let rest = rest.strip_prefix('`')?;
    rest.split('`').next()
}

/// Dotted path of the deepest key or value containing byte `offset`. A table's own span covers
/// only its `[header]`, so every table is searched, not just those whose span contains `offset`.
fn path_at(table: &DeTable<'_>, offset: usize) -> Option<String> {
    table.iter().find_map(|(key, value)| {
        let key_name = key.get_ref().to_string();
        if key.span().contains(&offset) {
            return Some(key_name);
        }
        value_path_at(value, offset).map(|rest| format!("{key_name}{rest}"))
    })
}

/// Path of `offset` inside `value`, relative to it (`""`, `.field`, `[2].field`).
fn value_path_at(value: &Spanned<DeValue<'_>>, offset: usize) -> Option<String> {
    let inner = match value.get_ref() {
        DeValue::Table(table) => path_at(table, offset).map(|path| format!(".{path}")),
        DeValue::Array(items) => items.iter().enumerate().find_map(|(index, item)| {
            value_path_at(item, offset).map(|rest| format!("[{index}]{rest}"))
        }),
        _ => None,
    };
    inner.or_else(|| value.span().contains(&offset).then(String::new))
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"
[task]
name = "demo"
description = "Move the cup next to the bowl."

[[entities]]
name = "gripper"
prompt = "robot gripper"
kind = "robot_part"

[[entities]]
name = "cup"
prompt = "red cup"
kind = "movable_object"

[[entities]]
name = "bowl"
prompt = "small bowl"
kind = "movable_object"
"#;

    #[test]
    fn minimal_spec_gets_defaults_and_all_pairs() {
        let spec = parse_spec("demo.toml", MINIMAL).unwrap();
        assert_eq!(spec.rate_hz, 10.0);
        assert_eq!(spec.period_ns(), 100_000_000);
        let names: Vec<&str> = spec.relationships.iter().map(|r| r.name.as_str()).collect();
        assert_eq!(names, ["gripper-cup", "gripper-bowl", "cup-bowl"]);
        assert_eq!(spec.budget.encoder_widths, defaults::ENCODER_WIDTHS);
        assert_eq!(spec.budget.deadline_ns(), 10_000_000);
        assert_eq!(spec.detection.gate_mode, GateMode::Gate);
        assert_eq!(spec.detection.calibration, CalibrationRule::Relationship);
    }

    #[test]
    fn calibration_rule_is_parsed() {
        let input = format!("{MINIMAL}\n[detection]\ncalibration = \"detector\"\n");
        let spec = parse_spec("demo.toml", &input).unwrap();
        assert_eq!(spec.detection.calibration, CalibrationRule::Detector);
    }

    #[test]
    fn combine_is_parsed_and_summing_needs_the_detector_rule() {
        let spec = parse_spec("demo.toml", MINIMAL).unwrap();
        assert_eq!(spec.detection.combine, Combine::Max);
        let input =
            format!("{MINIMAL}\n[detection]\ncalibration = \"detector\"\ncombine = \"sum\"\n");
        let spec = parse_spec("demo.toml", &input).unwrap();
        assert_eq!(spec.detection.combine, Combine::Sum);
        let input = format!("{MINIMAL}\n[detection]\ncombine = \"sum\"\n");
        let errors = parse_spec("demo.toml", &input).unwrap_err();
        assert_eq!(errors.len(), 1);
        assert_eq!(errors[0].field, "detection.combine");
        assert!(errors[0].to_string().contains("calibration = \"detector\""));
    }

    #[test]
    fn a_held_progress_and_the_progress_regression_go_together() {
        let input = format!(
            "{MINIMAL}\n[detection]\nmonotone_progress = true\nprogress_regression = true\n"
        );
        let spec = parse_spec("demo.toml", &input).unwrap();
        assert!(spec.detection.monotone_progress && spec.detection.progress_regression);
    }

    #[test]
    fn explicit_relationships_keep_their_order() {
        let input = format!(
            "{MINIMAL}\n[[relationships]]\na = \"cup\"\nb = \"bowl\"\n\n[[relationships]]\na = \"gripper\"\nb = \"cup\"\n"
        );
        let spec = parse_spec("demo.toml", &input).unwrap();
        let pairs: Vec<(usize, usize)> = spec.relationships.iter().map(|r| (r.a, r.b)).collect();
        assert_eq!(pairs, [(1, 2), (0, 1)]);
    }

    #[test]
    fn all_errors_are_collected() {
        let input = MINIMAL
            .replace("\"robot_part\"", "\"robot\"")
            .replace("\"cup\"", "\"Cup\"")
            + "\n[detection]\nalpha = 1.5\n";
        let errors = parse_spec("demo.toml", &input).unwrap_err();
        let fields: Vec<&str> = errors.iter().map(|e| e.field.as_str()).collect();
        assert_eq!(
            fields,
            ["entities[0].kind", "entities[1].name", "detection.alpha"]
        );
    }

    #[test]
    fn wrong_type_names_the_nested_field() {
        let input = format!("{MINIMAL}\n[budget]\nencoder_widths = [64, \"wide\"]\n");
        let errors = parse_spec("demo.toml", &input).unwrap_err();
        assert_eq!(errors.len(), 1);
        assert_eq!(errors[0].field, "budget.encoder_widths[1]");
        assert_eq!(errors[0].line, input.lines().count());
    }

    #[test]
    fn over_the_entity_limit_no_pair_is_built() {
        let mut input = "[task]\nname = \"t\"\ndescription = \"d\"\n".to_owned();
        for i in 0..200 {
            input.push_str(&format!(
                "[[entities]]\nname = \"e{i}\"\nprompt = \"p\"\nkind = \"environment\"\n"
            ));
        }
        let raw: RawSpec = toml::from_str(&input).unwrap();
        let mut checker = Checker {
            file: "t.toml",
            input: &input,
            errors: Vec::new(),
        };
        let spec = checker.check(raw);
        assert_eq!(checker.errors.len(), 1);
        assert_eq!(checker.errors[0].field, "entities");
        // All pairs of 200 entities would be 19900 relationships.
        assert!(spec.entities.is_empty() && spec.relationships.is_empty());
    }

    #[test]
    fn typo_suggestions() {
        assert_eq!(
            closest("bolw", &["gripper", "cylinder", "bowl"]),
            Some("bowl")
        );
        assert_eq!(closest("table", &["gripper", "cup"]), None);
        assert_eq!(edit_distance("kitten", "sitting"), 3);
        assert_eq!(suggest_identifier("Pick Place"), "pick_place");
        assert_eq!(suggest_identifier("2cups"), "x_2cups");
        assert_eq!(suggest_identifier(&"A".repeat(100)), "a".repeat(32));
        assert_eq!(closest(&"b".repeat(1000), &["b"]), None);
    }
}
