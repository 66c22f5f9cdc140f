//! A small builder for ONNX graphs: nodes with named outputs, float32 and int64 initializers
//! stored as little-endian `raw_data`, statically shaped graph inputs and outputs, and the
//! model wrapper (IR version, opset, producer).
//!
//! The builders of [`crate::encoder`], [`crate::rnd`] and [`crate::aux`] only describe their
//! network through it; everything about the protobuf encoding is here and in [`crate::proto`].

use firmware_like_runtime::layout::{Dense, Mlp};
use prost::Message;

use crate::proto::attribute_proto::AttributeType;
use crate::proto::tensor_proto::DataType;
use crate::proto::tensor_shape_proto::{Dimension, dimension};
use crate::proto::{
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, StringStringEntryProto,
    TensorProto, TensorShapeProto, TypeProto, ValueInfoProto, type_proto,
};
use crate::{IR_VERSION, OPSET, PRODUCER_NAME};

/// An attribute value.
#[derive(Clone, Debug)]
pub(crate) enum Attr {
    Int(i64),
    Float(f32),
    Ints(Vec<i64>),
}

/// A graph under construction.
#[derive(Debug)]
pub(crate) struct Graph {
    name: String,
    doc: String,
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
    inputs: Vec<ValueInfoProto>,
    outputs: Vec<ValueInfoProto>,
}

impl Graph {
    pub(crate) fn new(name: &str, doc: &str) -> Graph {
        Graph {
            name: name.to_string(),
            doc: doc.to_string(),
            nodes: Vec::new(),
            initializers: Vec::new(),
            inputs: Vec::new(),
            outputs: Vec::new(),
        }
    }

    /// Declares a float32 graph input of static `shape`.
    pub(crate) fn input(&mut self, name: &str, shape: &[usize]) -> String {
        self.inputs.push(value_info(name, shape));
        name.to_string()
    }

    /// Declares the float32 value `name` a graph output of static `shape`.
    pub(crate) fn output(&mut self, name: &str, shape: &[usize]) {
        self.outputs.push(value_info(name, shape));
    }

    /// A float32 initializer of `shape` holding `values` (row-major).
    pub(crate) fn floats(&mut self, name: &str, shape: &[usize], values: &[f32]) -> String {
        debug_assert_eq!(shape.iter().product::<usize>(), values.len(), "{name}");
        let raw = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.tensor(name, shape, DataType::Float, raw)
    }

    /// An int64 initializer of `shape` holding `values`.
    pub(crate) fn ints(&mut self, name: &str, shape: &[usize], values: &[i64]) -> String {
        debug_assert_eq!(shape.iter().product::<usize>(), values.len(), "{name}");
        let raw = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.tensor(name, shape, DataType::Int64, raw)
    }

    fn tensor(&mut self, name: &str, shape: &[usize], ty: DataType, raw: Vec<u8>) -> String {
        self.initializers.push(TensorProto {
            dims: dims(shape),
            data_type: Some(ty as i32),
            name: Some(name.to_string()),
            raw_data: Some(raw),
            ..TensorProto::default()
        });
        name.to_string()
    }

    /// Adds node `name` computing `op_type(inputs)` into `outputs` (value names); returns the
    /// first output's name.
    pub(crate) fn node(
        &mut self,
        op_type: &str,
        name: &str,
        inputs: &[&str],
        outputs: &[&str],
        attrs: &[(&str, Attr)],
    ) -> String {
        self.nodes.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: outputs.iter().map(|s| s.to_string()).collect(),
            name: Some(name.to_string()),
            op_type: Some(op_type.to_string()),
            domain: Some(String::new()),
            attribute: attrs.iter().map(|(n, a)| attribute(n, a)).collect(),
            ..NodeProto::default()
        });
        outputs[0].to_string()
    }

    /// Node `name` with one output, also called `name`.
    pub(crate) fn op(
        &mut self,
        op_type: &str,
        name: &str,
        inputs: &[&str],
        attrs: &[(&str, Attr)],
    ) -> String {
        self.node(op_type, name, inputs, &[name], attrs)
    }

    /// The layer `layer` of the bundle-order `params` on `x`: `x W^T + b` with `W`
    /// `[fan_out][fan_in]` as a `Gemm` with `transB = 1`; initializers `<name>.weight` and
    /// `<name>.bias`.
    pub(crate) fn dense(&mut self, name: &str, x: &str, layer: Dense, params: &[f32]) -> String {
        let w = self.floats(
            &format!("{name}.weight"),
            &[layer.fan_out, layer.fan_in],
            &params[layer.weight..layer.bias],
        );
        let b = self.floats(
            &format!("{name}.bias"),
            &[layer.fan_out],
            &params[layer.bias..layer.end()],
        );
        self.op("Gemm", name, &[x, &w, &b], &[("transB", Attr::Int(1))])
    }

    /// `(x - mean) * (1 / std)` over `mean` and `std` (`n` values each) as the runtime computes
    /// it: the reciprocal taken in f32 here, as the runtime's loader stores it.
    pub(crate) fn normalise(&mut self, x: &str, mean: &[f32], std: &[f32]) -> String {
        let n = mean.len();
        let mean = self.floats("norm.mean", &[n], mean);
        let inv_std: Vec<f32> = std.iter().map(|&s| 1.0 / s).collect();
        let inv_std = self.floats("norm.inv_std", &[n], &inv_std);
        let centred = self.op("Sub", "norm.centred", &[x, &mean], &[]);
        self.op("Mul", "norm", &[&centred, &inv_std], &[])
    }

    /// The MLP `mlp` named `prefix` on `x`: hidden layers ReLU, FiLM-modulated when `film`
    /// names the FiLM output (gamma then beta per hidden layer, the runtime's offsets), the
    /// output layer linear. Returns the output's name.
    pub(crate) fn mlp(
        &mut self,
        prefix: &str,
        mlp: &Mlp,
        params: &[f32],
        x: &str,
        film: Option<&str>,
    ) -> String {
        let layers = mlp.layers();
        let last = layers.len() - 1;
        let mut h = x.to_string();
        let mut film_at = 0;
        for (l, &layer) in layers.iter().enumerate() {
            let p = format!("{prefix}.{l}");
            h = self.dense(&p, &h, layer, params);
            if l == last {
                break;
            }
            if let Some(film) = film {
                let w = layer.fan_out;
                let gamma = self.slice(&format!("{p}.gamma"), film, film_at, film_at + w);
                let beta = self.slice(&format!("{p}.beta"), film, film_at + w, film_at + 2 * w);
                film_at += 2 * w;
                let scaled = self.op("Mul", &format!("{p}.scaled"), &[&gamma, &h], &[]);
                h = self.op("Add", &format!("{p}.shifted"), &[&scaled, &beta], &[]);
            }
            h = self.op("Relu", &format!("{p}.act"), &[&h], &[]);
        }
        h
    }

    /// Columns `start..end` of the `[1, C]` value `x`.
    fn slice(&mut self, name: &str, x: &str, start: usize, end: usize) -> String {
        let starts = self.ints(&format!("{name}.starts"), &[1], &[start as i64]);
        let ends = self.ints(&format!("{name}.ends"), &[1], &[end as i64]);
        let axes = self.ints(&format!("{name}.axes"), &[1], &[1]);
        self.op("Slice", name, &[x, &starts, &ends, &axes], &[])
    }

    /// The serialised model around this graph.
    pub(crate) fn into_model(self, doc: &str) -> Vec<u8> {
        let graph = GraphProto {
            node: self.nodes,
            name: Some(self.name),
            initializer: self.initializers,
            doc_string: Some(self.doc),
            input: self.inputs,
            output: self.outputs,
            ..GraphProto::default()
        };
        ModelProto {
            ir_version: Some(IR_VERSION),
            opset_import: vec![OperatorSetIdProto {
                domain: Some(String::new()),
                version: Some(OPSET),
            }],
            producer_name: Some(PRODUCER_NAME.to_string()),
            producer_version: Some(crate::EXPORTER_VERSION.to_string()),
            domain: Some(String::new()),
            model_version: Some(1),
            doc_string: Some(doc.to_string()),
            graph: Some(graph),
            metadata_props: vec![StringStringEntryProto {
                key: Some("exporter".to_string()),
                value: Some(format!("{PRODUCER_NAME} {}", crate::EXPORTER_VERSION)),
            }],
        }
        .encode_to_vec()
    }
}

fn dims(shape: &[usize]) -> Vec<i64> {
    // Shapes come from compiled task budgets (at most thousands per axis): always fit.
    shape.iter().map(|&d| d as i64).collect()
}

fn value_info(name: &str, shape: &[usize]) -> ValueInfoProto {
    ValueInfoProto {
        name: Some(name.to_string()),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: Some(DataType::Float as i32),
                shape: Some(TensorShapeProto {
                    dim: dims(shape)
                        .into_iter()
                        .map(|d| Dimension {
                            value: Some(dimension::Value::DimValue(d)),
                            denotation: None,
                        })
                        .collect(),
                }),
            })),
            denotation: None,
        }),
        doc_string: None,
    }
}

fn attribute(name: &str, value: &Attr) -> AttributeProto {
    let mut a = AttributeProto {
        name: Some(name.to_string()),
        ..AttributeProto::default()
    };
    match value {
        Attr::Int(i) => {
            a.r#type = Some(AttributeType::Int as i32);
            a.i = Some(*i);
        }
        Attr::Float(f) => {
            a.r#type = Some(AttributeType::Float as i32);
            a.f = Some(*f);
        }
        Attr::Ints(ints) => {
            a.r#type = Some(AttributeType::Ints as i32);
            a.ints.clone_from(ints);
        }
    }
    a
}
