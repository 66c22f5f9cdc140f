//! The stable spec hash.
//!
//! A model bundle records the hash of the spec it was trained for; the runtime refuses a bundle
//! whose hash differs from the compiled task's. The hash is FNV-1a (64 bit) over a canonical text
//! of the normalised spec: defaults filled in, the relationship list expanded, floats by their
//! exact bits. So formatting, comments, key order and writing a default out explicitly do not
//! change it; anything the trained model depends on does (name, rate, entities with their
//! prompts and kinds, relationships, budget, detection and training settings). The description is
//! left out on purpose: fixing a typo in it must not invalidate trained models.
//!
//! FNV-1a is written here rather than taken from a crate because its definition is two lines
//! and the value must never change with a dependency upgrade.

use std::fmt::Write;

use firmware_like_runtime::tables::{CalibrationRule, Combine, EntityKind};

use crate::model::TaskSpec;

/// Version tag of the canonical form; bump it only together with a bundle format change.
const CANONICAL_VERSION: &str = "rafail-spec-canonical/1";

/// The canonical text the hash is computed over (one `key=value` per line).
pub fn canonical_text(spec: &TaskSpec) -> String {
    let mut out = String::new();
    let mut line = |key: &str, value: &dyn std::fmt::Display| {
        // Writing to a String cannot fail.
        let _ = writeln!(out, "{key}={value}");
    };
    let float = |x: f64| format!("{:016x}", x.to_bits());
    let list = |xs: &[usize]| {
        xs.iter()
            .map(ToString::to_string)
            .collect::<Vec<_>>()
            .join(",")
    };
    line("version", &CANONICAL_VERSION);
    line("name", &spec.name);
    line("rate_hz", &float(spec.rate_hz));
    for entity in &spec.entities {
        line(
            "entity",
            &format!("{}|{}|{}", entity.name, entity.kind.as_str(), entity.prompt),
        );
    }
    for rel in &spec.relationships {
        line("relationship", &format!("{},{}", rel.a, rel.b));
    }
    let b = &spec.budget;
    line("budget.points_per_entity", &b.points_per_entity);
    line("budget.min_points_per_entity", &b.min_points_per_entity);
    line("budget.observation_points", &b.observation_points);
    line("budget.knn_k", &b.knn_k);
    line("budget.encoder_widths", &list(&b.encoder_widths));
    line("budget.shared_width", &b.shared_width);
    line("budget.latent_dim", &b.latent_dim);
    line("budget.rnd_widths", &list(&b.rnd_widths));
    line("budget.rnd_output_dim", &b.rnd_output_dim);
    line("budget.film_width", &b.film_width);
    line("budget.aux_widths", &list(&b.aux_widths));
    line("budget.deadline_ms", &float(b.deadline_ms));
    line("detection.theta_imp", &float(spec.detection.theta_imp));
    line("detection.alpha", &float(spec.detection.alpha));
    line("detection.gate_mode", &spec.detection.gate_mode.as_str());
    // Added after version 1 of the canonical form: written only when it is not the default, so
    // the hashes (and the bundles trained) of specs that do not set it stay valid.
    if spec.detection.persistence_ticks != crate::model::defaults::PERSISTENCE_TICKS {
        line(
            "detection.persistence_ticks",
            &spec.detection.persistence_ticks,
        );
    }
    if spec.detection.evidence_ticks != crate::model::defaults::EVIDENCE_TICKS {
        line("detection.evidence_ticks", &spec.detection.evidence_ticks);
    }
    // Compared with the rule before the field existed (each tick's own progress).
    if spec.detection.monotone_progress {
        line(
            "detection.monotone_progress",
            &spec.detection.monotone_progress,
        );
    }
    // Compared with the rule before the field existed (no alarm on progress falling back).
    if spec.detection.progress_regression {
        line(
            "detection.progress_regression",
            &spec.detection.progress_regression,
        );
    }
    // Added later in the same way. Compared with the rule every spec had before the field
    // existed (not with the current default), so a hash always says which rule calibrated.
    if spec.detection.calibration != CalibrationRule::Relationship {
        line(
            "detection.calibration",
            &spec.detection.calibration.as_str(),
        );
    }
    // Added later in the same way (the rule before it existed: each relationship on its own).
    if spec.detection.combine != Combine::Max {
        line("detection.combine", &spec.detection.combine.as_str());
    }
    line(
        "training.progress_tolerance",
        &float(spec.training.progress_tolerance),
    );
    // Added later: an environment entity's pair-cloud points are its part near the partner
    // (runtime `pair` module), no longer its whole-view sample. Written only for specs with an
    // environment entity, whose models the change invalidates; the others' hashes stay.
    for entity in spec
        .entities
        .iter()
        .filter(|entity| entity.kind == EntityKind::Environment)
    {
        line("pairs.near_partner", &entity.name);
    }
    out
}

/// FNV-1a 64 of the canonical text.
pub fn spec_hash(spec: &TaskSpec) -> u64 {
    fnv1a64(canonical_text(spec).as_bytes())
}

/// FNV-1a, 64-bit (the runtime's, so every hash in the project is the same function).
pub use firmware_like_runtime::hash::fnv1a64;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::parse_spec;

    const SPEC: &str = r#"
[task]
name = "demo"
description = "Move the cup."
[[entities]]
name = "gripper"
prompt = "gripper"
kind = "robot_part"
[[entities]]
name = "cup"
prompt = "cup"
kind = "movable_object"
"#;

    #[test]
    fn fnv_matches_reference_vectors() {
        assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a64(b"foobar"), 0x8594_4171_f739_67e8);
    }

    #[test]
    fn formatting_defaults_and_description_do_not_change_the_hash() {
        let base = parse_spec("a.toml", SPEC).unwrap().spec_hash();
        let explicit = format!(
            "# comment\n{}\n[[relationships]]\na = \"gripper\"\nb = \"cup\"\n[budget]\nknn_k = 16\n[detection]\ngate_mode = \"gate\"\npersistence_ticks = 1\nevidence_ticks = 1\nmonotone_progress = false\nprogress_regression = false\ncalibration = \"relationship\"\n",
            SPEC.replace("Move the cup.", "Move the red cup.")
        );
        assert_eq!(parse_spec("b.toml", &explicit).unwrap().spec_hash(), base);
    }

    #[test]
    fn fields_added_later_keep_the_hash_of_specs_that_do_not_set_them() {
        // The hash of SPEC before `detection.persistence_ticks` and `detection.calibration`
        // existed (computed by that version): bundles trained then must keep loading.
        let spec = parse_spec("a.toml", SPEC).unwrap();
        assert_eq!(spec.spec_hash(), 0xe87a_6ac5_42b0_5504);
        assert!(!canonical_text(&spec).contains("calibration"));
        assert!(!canonical_text(&spec).contains("pairs."));
    }

    #[test]
    fn an_environment_entity_is_marked_as_sampled_near_its_partner() {
        let spec = SPEC.replace("kind = \"movable_object\"", "kind = \"environment\"");
        let text = canonical_text(&parse_spec("a.toml", &spec).unwrap());
        assert!(text.ends_with("pairs.near_partner=cup\n"), "{text}");
    }

    #[test]
    fn model_relevant_changes_do() {
        let base = parse_spec("a.toml", SPEC).unwrap().spec_hash();
        for changed in [
            SPEC.replace("prompt = \"cup\"", "prompt = \"mug\""),
            format!("{SPEC}[budget]\nknn_k = 8\n"),
            format!("{SPEC}[detection]\nalpha = 0.2\n"),
            format!("{SPEC}[detection]\npersistence_ticks = 3\n"),
            format!("{SPEC}[detection]\nevidence_ticks = 5\n"),
            format!("{SPEC}[detection]\nmonotone_progress = true\n"),
            format!("{SPEC}[detection]\nprogress_regression = true\n"),
            format!("{SPEC}[detection]\ncalibration = \"detector\"\n"),
            format!("{SPEC}[training]\nprogress_tolerance = 0.2\n"),
            SPEC.replace("kind = \"movable_object\"", "kind = \"environment\""),
            SPEC.replace("name = \"demo\"", "name = \"demo2\""),
        ] {
            assert_ne!(
                parse_spec("b.toml", &changed).unwrap().spec_hash(),
                base,
                "{changed}"
            );
        }
    }
}
