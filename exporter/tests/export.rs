//! The exported models decode back as ONNX protobuf with the promised opset, inputs, outputs,
//! shapes and initializers (sizes from the runtime's layouts, derived constants as the runtime
//! derives them); every node reads only defined values; the manifest round-trips; and every
//! refusal gives its error.

use std::collections::{HashMap, HashSet};

use firmware_like_runtime::bundle::{self, Bundle, Shapes};
use firmware_like_runtime::layout::{AuxLayout, EncoderLayout, RndLayout, aux_inputs};
use firmware_like_runtime::tables::TaskTable;
use prost::Message;
use rafail_exporter::proto::tensor_proto::DataType;
use rafail_exporter::proto::tensor_shape_proto::dimension;
use rafail_exporter::proto::{ModelProto, TensorProto, ValueInfoProto, type_proto};
use rafail_exporter::*;

fn pickplace() -> &'static TaskTable {
    rafail::task("pickplace").expect("pickplace is compiled in")
}

fn layouts(task: &TaskTable) -> (EncoderLayout, RndLayout, AuxLayout) {
    let shapes = Shapes::of(task);
    (
        shapes.encoder_layout().unwrap(),
        shapes.rnd_layout().unwrap(),
        shapes.aux_layout().unwrap(),
    )
}

fn decode(bytes: &[u8]) -> ModelProto {
    ModelProto::decode(bytes).expect("a valid ModelProto")
}

/// (name, element type, shape) of a graph input or output.
fn signature(v: &ValueInfoProto) -> (String, i32, Vec<i64>) {
    let Some(type_proto::Value::TensorType(t)) = v.r#type.as_ref().and_then(|t| t.value.clone())
    else {
        panic!("{:?} is not a tensor", v.name);
    };
    let shape = t
        .shape
        .expect("static shape")
        .dim
        .iter()
        .map(|d| match d.value {
            Some(dimension::Value::DimValue(n)) => n,
            ref other => panic!("{:?}: dimension {other:?}", v.name),
        })
        .collect();
    (v.name.clone().unwrap(), t.elem_type.unwrap(), shape)
}

fn float(name: &str, shape: &[usize]) -> (String, i32, Vec<i64>) {
    (
        name.to_string(),
        DataType::Float as i32,
        shape.iter().map(|&d| d as i64).collect(),
    )
}

/// Checks the model header and the value graph (every node input defined before use, every
/// output defined once, the graph outputs produced); returns the initializers by name.
fn check_model(
    model: &ModelProto,
    inputs: &[(String, i32, Vec<i64>)],
    outputs: &[(String, i32, Vec<i64>)],
) -> HashMap<String, TensorProto> {
    assert_eq!(model.ir_version, Some(IR_VERSION));
    assert_eq!(model.ir_version, Some(8));
    assert_eq!(model.producer_name.as_deref(), Some("rafail-exporter"));
    assert_eq!(model.opset_import.len(), 1);
    assert_eq!(model.opset_import[0].domain.as_deref(), Some(""));
    assert_eq!(model.opset_import[0].version, Some(17));
    let graph = model.graph.as_ref().expect("a graph");
    let got: Vec<_> = graph.input.iter().map(signature).collect();
    assert_eq!(got, inputs);
    let got: Vec<_> = graph.output.iter().map(signature).collect();
    assert_eq!(got, outputs);

    let mut inits = HashMap::new();
    for t in &graph.initializer {
        let name = t.name.clone().unwrap();
        let n: i64 = t.dims.iter().product();
        let width = match t.data_type {
            Some(1) => 4,
            Some(7) => 8,
            other => panic!("{name}: data type {other:?}"),
        };
        assert_eq!(
            t.raw_data.as_ref().map(Vec::len),
            Some(n as usize * width),
            "{name}"
        );
        assert!(
            inits.insert(name.clone(), t.clone()).is_none(),
            "{name} twice"
        );
    }
    let mut defined: HashSet<String> = inits.keys().cloned().collect();
    defined.extend(inputs.iter().map(|i| i.0.clone()));
    let mut names = HashSet::new();
    for node in &graph.node {
        let name = node.name.clone().unwrap();
        assert!(names.insert(name.clone()), "node {name} twice");
        assert_eq!(node.domain.as_deref(), Some(""), "{name}");
        for input in &node.input {
            assert!(defined.contains(input), "{name} reads undefined `{input}`");
        }
        for output in &node.output {
            assert!(
                defined.insert(output.clone()),
                "{name} redefines `{output}`"
            );
        }
    }
    for output in outputs {
        assert!(
            defined.contains(&output.0),
            "output {} not produced",
            output.0
        );
    }
    inits
}

fn floats(t: &TensorProto) -> Vec<f32> {
    assert_eq!(t.data_type, Some(DataType::Float as i32));
    t.raw_data
        .as_ref()
        .unwrap()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

fn ints(t: &TensorProto) -> Vec<i64> {
    assert_eq!(t.data_type, Some(DataType::Int64 as i32));
    t.raw_data
        .as_ref()
        .unwrap()
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

fn float_count(inits: &HashMap<String, TensorProto>) -> usize {
    inits
        .values()
        .filter(|t| t.data_type == Some(DataType::Float as i32))
        .map(|t| t.dims.iter().product::<i64>() as usize)
        .sum()
}

fn op_types(model: &ModelProto) -> Vec<String> {
    let graph = model.graph.as_ref().unwrap();
    graph
        .node
        .iter()
        .map(|n| n.op_type.clone().unwrap())
        .collect()
}

#[test]
fn every_task_exports_models_with_the_promised_signatures_and_weights() {
    for &task in rafail::TASKS.iter() {
        let mut bundle = Bundle::random(task, 3);
        // Non-trivial normalisation, so that the reciprocal is visible.
        let (enc, rnd, aux) = layouts(task);
        for (i, block) in bundle.rnd.iter_mut().enumerate() {
            for (c, v) in block.params[rnd.mean..rnd.mean + rnd.latent]
                .iter_mut()
                .enumerate()
            {
                *v = 0.01 * (c + i) as f32;
            }
            for (c, v) in block.params[rnd.std..rnd.std + rnd.latent]
                .iter_mut()
                .enumerate()
            {
                *v = 0.3 + 0.07 * c as f32;
            }
        }
        for (c, v) in bundle.estimator[aux.std..aux.std + aux.inputs]
            .iter_mut()
            .enumerate()
        {
            *v = 0.5 + 0.11 * c as f32;
        }
        let exported = export(task, &bundle).unwrap_or_else(|e| panic!("{}: {e}", task.name));
        let b = &task.budget;
        let (p, l, r) = (b.points_per_pair(), b.latent_dim, task.relationships.len());

        // Encoder.
        let model = decode(&exported.encoder);
        let inits = check_model(
            &model,
            &[float(ENCODER_INPUT, &[1, p, 5])],
            &[float(ENCODER_OUTPUT, &[1, l])],
        );
        // Every parameter once (W split into W_a - W_b and W_b), plus the constants 2 and eps.
        assert_eq!(float_count(&inits), enc.total + 2, "{}", task.name);
        let ops = op_types(&model);
        for (op, count) in [
            ("TopK", enc.count),
            ("Gather", enc.count),
            ("LeakyRelu", enc.count + 1),
            ("ReduceMax", enc.count + 1),
            ("ReduceMean", 1),
        ] {
            assert_eq!(
                ops.iter().filter(|o| *o == op).count(),
                count,
                "{}: {op}",
                task.name
            );
        }
        for (li, layer) in enc.edge_layers().iter().enumerate() {
            let (c_in, c_out) = (layer.c_in, layer.c_out);
            let a = floats(&inits[&format!("edge{li}.a_weight")]);
            let bw = floats(&inits[&format!("edge{li}.b_weight")]);
            assert_eq!(
                inits[&format!("edge{li}.a_weight")].dims,
                [c_out as i64, c_in as i64]
            );
            let w = &bundle.encoder[layer.weight..layer.bias];
            for o in 0..c_out {
                for c in 0..c_in {
                    let (wa, wb) = (w[o * 2 * c_in + c], w[o * 2 * c_in + c_in + c]);
                    assert_eq!(a[o * c_in + c].to_bits(), (wa - wb).to_bits());
                    assert_eq!(bw[o * c_in + c].to_bits(), wb.to_bits());
                }
            }
            assert_eq!(
                floats(&inits[&format!("edge{li}.bias")]),
                &bundle.encoder[layer.bias..layer.bias + c_out]
            );
            assert_eq!(ints(&inits[&format!("edge{li}.k")]), [b.knn_k as i64]);
        }
        assert_eq!(
            floats(&inits["latent_layer.weight"]),
            &bundle.encoder[enc.latent.weight..enc.latent.bias]
        );
        assert_eq!(
            inits["shared.weight"].dims,
            [b.shared_width as i64, enc.concat as i64]
        );

        // RND models.
        assert_eq!(exported.rnds.len(), r);
        for (k, (rnd_model, info)) in exported.rnds.iter().zip(task.relationships).enumerate() {
            assert_eq!(rnd_model.relationship, info.name);
            assert_eq!(rnd_model.file, format!("rnd_{}.onnx", info.name));
            let model = decode(&rnd_model.model);
            let inits = check_model(
                &model,
                &[
                    float(RND_LATENT_INPUT, &[1, l]),
                    float(RND_PROGRESS_INPUT, &[1, 1]),
                ],
                &[float(RND_OUTPUT, &[1])],
            );
            assert_eq!(float_count(&inits), rnd.total, "{}", info.name);
            let params = &bundle.rnd[k].params;
            assert_eq!(floats(&inits["norm.mean"]), &params[rnd.mean..rnd.mean + l]);
            let inv: Vec<u32> = params[rnd.std..rnd.std + l]
                .iter()
                .map(|s| (1.0 / s).to_bits())
                .collect();
            let got: Vec<u32> = floats(&inits["norm.inv_std"])
                .iter()
                .map(|v| v.to_bits())
                .collect();
            assert_eq!(got, inv);
            assert_eq!(
                floats(&inits["film.out.bias"]),
                &params[rnd.film_out.bias..rnd.film_out.end()]
            );
            assert_eq!(
                floats(&inits["target_film.out.bias"]),
                &params[rnd.target_film_out.bias..rnd.target_film_out.end()]
            );
            assert_eq!(
                floats(&inits["predictor.0.weight"]),
                &params[rnd.predictor.layers()[0].weight..rnd.predictor.layers()[0].bias]
            );
            // The FiLM slices of both networks: gamma then beta per hidden layer, at the
            // runtime's offsets.
            for net in ["target", "predictor"] {
                let mut at = 0;
                for (h, &width) in b.rnd_widths.iter().enumerate() {
                    let g = format!("{net}.{h}.gamma");
                    assert_eq!(ints(&inits[&format!("{g}.starts")]), [at as i64]);
                    assert_eq!(ints(&inits[&format!("{g}.ends")]), [(at + width) as i64]);
                    let bt = format!("{net}.{h}.beta");
                    assert_eq!(ints(&inits[&format!("{bt}.starts")]), [(at + width) as i64]);
                    assert_eq!(
                        ints(&inits[&format!("{bt}.ends")]),
                        [(at + 2 * width) as i64]
                    );
                    at += 2 * width;
                }
                assert_eq!(at, rnd.film_out.fan_out);
            }
        }

        // Estimator.
        let model = decode(&exported.aux);
        let d = aux_inputs(task.entities.len());
        let inits = check_model(
            &model,
            &[float(AUX_INPUT, &[1, d])],
            &[float(AUX_OUTPUT, &[1, r + 1])],
        );
        assert_eq!(float_count(&inits), aux.total);
        let inv: Vec<f32> = bundle.estimator[aux.std..aux.std + d]
            .iter()
            .map(|s| 1.0 / s)
            .collect();
        assert_eq!(floats(&inits["norm.inv_std"]), inv);
        assert_eq!(op_types(&model).last().map(String::as_str), Some("Sigmoid"));
    }
}

#[test]
fn the_manifest_describes_the_export_and_round_trips() {
    let task = pickplace();
    let mut bundle = Bundle::random(task, 9);
    bundle.thresholds = vec![0.25, 0.5, 0.75];
    bundle.calibration.method = 1;
    bundle.calibration.episodes = 12;
    bundle.calibration.data_hash = 0xabc;
    let exported = export(task, &bundle).unwrap();
    let m = &exported.manifest;
    assert_eq!(m.task, "pickplace");
    assert_eq!(m.spec_hash, format!("0x{:016x}", task.spec_hash));
    assert_eq!(m.spec_hash.len(), 18);
    assert_eq!(m.bundle_format_version, bundle::FORMAT_VERSION);
    let bytes = bundle.to_bytes();
    let crc = u32::from_le_bytes(bytes[16..20].try_into().unwrap());
    assert_eq!(m.bundle_checksum, format!("0x{crc:08x}"));
    assert_eq!(m.opset, OPSET);
    assert_eq!(m.ir_version, 8);
    assert_eq!(m.exporter, "rafail-exporter");
    assert_eq!(m.exporter_version, env!("CARGO_PKG_VERSION"));
    assert_eq!(m.gate_mode, task.detection.gate_mode.as_str());
    assert_eq!(m.theta_imp, task.detection.theta_imp);
    assert_eq!(m.persistence_ticks, task.detection.persistence_ticks);
    assert_eq!(m.evidence_ticks, task.detection.evidence_ticks);
    assert_eq!(m.monotone_progress, task.detection.monotone_progress);
    assert_eq!(m.progress_regression, task.detection.progress_regression);
    assert_eq!(m.progress_threshold, bundle.progress_threshold);
    assert_eq!(m.progress_threshold.is_some(), m.progress_regression);
    assert_eq!(m.calibration_rule, task.detection.calibration.as_str());
    assert_eq!(m.combine, task.detection.combine.as_str());
    let thresholds: Vec<(&str, f32)> = m
        .thresholds
        .iter()
        .map(|t| (t.relationship.as_str(), t.threshold))
        .collect();
    assert_eq!(
        thresholds,
        [
            ("gripper-cylinder", 0.25),
            ("gripper-bowl", 0.5),
            ("cylinder-bowl", 0.75)
        ]
    );
    assert_eq!(m.calibration.method, "cross-fit");
    assert_eq!(m.calibration.episodes, 12);
    assert_eq!(m.calibration.data_hash, "0x0000000000000abc");
    assert_eq!(m.calibration.alpha, bundle.calibration.alpha);

    // One entry per model file, in write order, with the models' own signatures.
    let files: Vec<String> = exported.files().into_iter().map(|f| f.0).collect();
    let entries: Vec<&str> = m.models.iter().map(|e| e.file.as_str()).collect();
    assert_eq!(files[..files.len() - 1], entries);
    assert_eq!(files.last().map(String::as_str), Some(MANIFEST_FILE));
    assert_eq!(m.models[0].role, ModelRole::Encoder);
    assert_eq!(m.models[0].inputs[0].shape, [1, 256, 5]);
    assert_eq!(
        m.models[1].relationship.as_deref(),
        Some("gripper-cylinder")
    );
    assert_eq!(m.models[1].inputs[1].name, RND_PROGRESS_INPUT);
    assert_eq!(m.models[4].role, ModelRole::Aux);
    assert_eq!(m.models[4].outputs[0].shape, [1, 4]);
    assert!(m.models.iter().all(|e| {
        e.inputs
            .iter()
            .chain(&e.outputs)
            .all(|t| t.dtype == "float32")
    }));

    let json = m.to_json();
    assert!(json.ends_with("}\n"));
    assert!(
        json.contains("\n  \"spec_hash\": \"0x"),
        "pretty JSON: {json}"
    );
    assert_eq!(&Manifest::from_json(&json).unwrap(), m);
}

#[test]
fn write_dir_writes_every_file() {
    let task = pickplace();
    let exported = export(task, &Bundle::random(task, 1)).unwrap();
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("exporter-write-dir/out");
    let _ = std::fs::remove_dir_all(&dir);
    let written = exported.write_dir(&dir).unwrap();
    let names: Vec<String> = written
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        [
            "encoder.onnx",
            "rnd_gripper-cylinder.onnx",
            "rnd_gripper-bowl.onnx",
            "rnd_cylinder-bowl.onnx",
            "aux.onnx",
            "manifest.json"
        ]
    );
    assert_eq!(std::fs::read(&written[0]).unwrap(), exported.encoder);
    let manifest = std::fs::read_to_string(&written[5]).unwrap();
    assert_eq!(Manifest::from_json(&manifest).unwrap(), exported.manifest);
}

#[test]
fn file_names_are_sanitised() {
    assert_eq!(rnd_file_name("gripper-cup"), "rnd_gripper-cup.onnx");
    assert_eq!(rnd_file_name("a b/c.d_e"), "rnd_a_b_c_d_e.onnx");
}

#[test]
fn exports_are_deterministic() {
    let task = pickplace();
    let bundle = Bundle::random(task, 5);
    let (a, b) = (
        export(task, &bundle).unwrap(),
        export(task, &bundle).unwrap(),
    );
    assert_eq!(a.files(), b.files());
    let other = export(task, &Bundle::random(task, 6)).unwrap();
    assert_ne!(a.encoder, other.encoder);
    assert_ne!(a.manifest.bundle_checksum, other.manifest.bundle_checksum);
}

fn refusal(task: &'static TaskTable, bundle: &Bundle) -> ExportError {
    match export(task, bundle) {
        Ok(_) => panic!("exported a bad bundle"),
        Err(e) => e,
    }
}

#[test]
fn bad_bundles_are_refused_with_their_errors() {
    let task = pickplace();
    let good = Bundle::random(task, 2);
    let (_, rnd, aux) = layouts(task);

    let pouring = rafail::task("pouring").expect("pouring is compiled in");
    let e = refusal(task, &Bundle::random(pouring, 2));
    assert_eq!(
        e,
        ExportError::WrongTask {
            expected: "pickplace",
            found: "pouring".into()
        }
    );
    assert!(
        e.to_string()
            .contains("for task `pouring`, not `pickplace`"),
        "{e}"
    );

    let mut b = good.clone();
    b.spec_hash ^= 1;
    let e = refusal(task, &b);
    assert_eq!(
        e,
        ExportError::SpecHash {
            expected: task.spec_hash,
            found: task.spec_hash ^ 1
        }
    );
    assert!(
        e.to_string().contains("retrain, or build with the spec"),
        "{e}"
    );

    let mut b = good.clone();
    b.shapes.encoder_widths[1] = 32;
    let e = refusal(task, &b);
    assert!(
        matches!(
            e,
            ExportError::Shape {
                field: "encoder_widths",
                ..
            }
        ),
        "{e:?}"
    );
    assert!(e.to_string().contains("[64, 32, 128]"), "{e}");

    let mut b = good.clone();
    b.gate_mode = 7;
    assert!(matches!(
        refusal(task, &b),
        ExportError::GateMode { found: 7, .. }
    ));
    let mut b = good.clone();
    b.theta_imp = f32::NAN;
    assert!(matches!(refusal(task, &b), ExportError::ThetaImp { .. }));

    let mut b = good.clone();
    b.encoder.pop();
    let e = refusal(task, &b);
    assert!(
        matches!(e, ExportError::ParamCount { block: Block::Encoder, found, expected } if found + 1 == expected),
        "{e:?}"
    );
    let mut b = good.clone();
    b.rnd.pop();
    assert!(matches!(
        refusal(task, &b),
        ExportError::ParamCount {
            block: Block::RndBlocks,
            expected: 3,
            found: 2
        }
    ));
    let mut b = good.clone();
    b.estimator.push(0.0);
    assert!(matches!(
        refusal(task, &b),
        ExportError::ParamCount {
            block: Block::Estimator,
            ..
        }
    ));

    let mut b = good.clone();
    b.encoder[123] = f32::NAN;
    let e = refusal(task, &b);
    assert_eq!(
        e,
        ExportError::NotFinite {
            block: Block::Encoder,
            index: 123
        }
    );
    assert!(
        e.to_string()
            .contains("value 123 of the encoder parameters"),
        "{e}"
    );
    let mut b = good.clone();
    b.rnd[2].params[rnd.target.layers()[0].weight] = f32::INFINITY;
    let e = refusal(task, &b);
    assert_eq!(
        e,
        ExportError::NotFinite {
            block: Block::Rnd {
                index: 2,
                relationship: "cylinder-bowl".into()
            },
            index: rnd.target.layers()[0].weight
        }
    );
    assert!(e.to_string().contains("`cylinder-bowl`"), "{e}");
    let mut b = good.clone();
    b.estimator[aux.total - 1] = f32::NEG_INFINITY;
    assert!(matches!(
        refusal(task, &b),
        ExportError::NotFinite {
            block: Block::Estimator,
            ..
        }
    ));

    let mut b = good.clone();
    b.rnd[1].params[rnd.std + 4] = 0.0;
    let e = refusal(task, &b);
    assert!(
        matches!(e, ExportError::NotPositive { block: Block::Rnd { index: 1, .. }, index, .. } if index == rnd.std + 4),
        "{e:?}"
    );
    // A mean may be negative; only the standard deviations must be positive.
    let mut b = good.clone();
    b.rnd[1].params[rnd.mean] = -3.0;
    b.estimator[aux.mean] = -3.0;
    assert!(export(task, &b).is_ok());
    let mut b = good.clone();
    b.estimator[aux.std] = -1.0;
    assert!(matches!(
        refusal(task, &b),
        ExportError::NotPositive {
            block: Block::Estimator,
            index,
            ..
        } if index == aux.std
    ));
    let mut b = good.clone();
    b.thresholds[0] = 0.0;
    assert!(matches!(
        refusal(task, &b),
        ExportError::NotPositive {
            block: Block::Thresholds,
            index: 0,
            ..
        }
    ));
    let e: Box<dyn std::error::Error> = Box::new(refusal(task, &b));
    assert!(e.to_string().contains("must be positive"));
}

#[test]
fn the_standalone_builders_make_the_models_export_makes() {
    let task = pickplace();
    let bundle = Bundle::random(task, 4);
    let exported = export(task, &bundle).unwrap();
    let (enc, rnd, aux) = layouts(task);
    let b = &task.budget;
    assert_eq!(
        encoder_model(&enc, b.points_per_pair(), b.knn_k, &bundle.encoder),
        exported.encoder
    );
    let name = task.relationships[1].name;
    assert_eq!(
        rnd_model(&rnd, name, &bundle.rnd[1].params),
        exported.rnds[1].model
    );
    assert_eq!(aux_model(&aux, &bundle.estimator), exported.aux);
    // Another cloud size than any task's.
    let model = decode(&encoder_model(&enc, 64, 8, &bundle.encoder));
    let inits = check_model(
        &model,
        &[float(ENCODER_INPUT, &[1, 64, 5])],
        &[float(ENCODER_OUTPUT, &[1, b.latent_dim])],
    );
    assert_eq!(ints(&inits["edge2.k"]), [8]);
}
