//! The generated tables match the shipped specs: entities and relationships in spec order,
//! the spec hash the spec library computes, and the `compiled` capacities.

#![cfg(rafail_task_pickplace)]

use rafail::pickplace;
use rafail::runtime::tables::{CalibrationRule, Combine, EntityKind, GateMode};

#[test]
fn pickplace_entities_and_relationships_are_in_spec_order() {
    let names: Vec<&str> = pickplace::ENTITY_TABLE.iter().map(|e| e.name).collect();
    assert_eq!(names, ["gripper", "cylinder", "bowl"]);
    let kinds: Vec<EntityKind> = pickplace::ENTITY_TABLE.iter().map(|e| e.kind).collect();
    assert_eq!(
        kinds,
        [
            EntityKind::RobotPart,
            EntityKind::MovableObject,
            EntityKind::MovableObject
        ]
    );
    let relationships: Vec<(&str, u8, u8)> = pickplace::RELATIONSHIP_TABLE
        .iter()
        .map(|r| (r.name, r.a, r.b))
        .collect();
    assert_eq!(
        relationships,
        [
            ("gripper-cylinder", 0, 1),
            ("gripper-bowl", 0, 2),
            ("cylinder-bowl", 1, 2)
        ]
    );
}

#[test]
fn pickplace_capacities_come_from_the_spec() {
    // Capacities are consts, usable as array lengths: the runtime's types are sized by them.
    let pair_cloud = [[0.0_f32; pickplace::PAIR_FEATURES]; pickplace::POINTS_PER_PAIR];
    assert_eq!(pair_cloud.len(), 256);
    assert_eq!(pickplace::ENTITIES, 3);
    assert_eq!(pickplace::RELATIONSHIPS, 3);
    assert_eq!(pickplace::KNN_K, 16);
    assert_eq!(pickplace::ENCODER_WIDTHS, [64, 64, 128]);
    assert_eq!(pickplace::ENCODER_CONCAT_WIDTH, 256);
    assert_eq!(pickplace::LATENT_DIM, 64);
    assert_eq!(pickplace::PERIOD_NS, 100_000_000);
    assert_eq!(pickplace::DEADLINE_NS, 10_000_000);
    let task = &pickplace::TASK;
    assert_eq!(task.detection.gate_mode, GateMode::Weight);
    assert_eq!(task.detection.theta_imp, 0.5);
    assert_eq!(task.detection.combine, Combine::Sum);
    assert_eq!(task.detection.calibration, CalibrationRule::Detector);
    assert_eq!(task.validate(), Ok(()));
}

#[test]
fn compiled_hash_is_the_spec_libraries_hash() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/task-specs/pickplace.toml");
    let spec =
        rafail_spec::parse_spec("pickplace.toml", &std::fs::read_to_string(path).unwrap()).unwrap();
    assert_eq!(pickplace::SPEC_HASH, spec.spec_hash());
    assert_eq!(pickplace::TASK.spec_hash, spec.spec_hash());
}

#[test]
fn task_list_and_compiled_capacities_cover_every_task() {
    assert_eq!(rafail::TASKS.len(), rafail::compiled::TASK_COUNT);
    assert_eq!(rafail::task("pickplace").map(|t| t.name), Some("pickplace"));
    assert!(rafail::task("unknown").is_none());
    for task in rafail::TASKS {
        assert!(task.entities.len() <= rafail::compiled::MAX_ENTITIES);
        assert!(task.relationships.len() <= rafail::compiled::MAX_RELATIONSHIPS);
        assert!(task.budget.points_per_pair() <= rafail::compiled::MAX_POINTS_PER_PAIR);
        assert!(rafail::compiled::TASK_NAMES.contains(&task.name));
    }
}
