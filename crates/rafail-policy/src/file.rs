//! The policy file (`.rfp`): `RFPOLICY`, a format version byte, a postcard body (task,
//! relationships, configuration, normalisation, every layer's weights and biases) and a CRC-32
//! of everything before it. Loading checks the checksum, the configuration, each layer's shape
//! against the configuration and every value's finiteness before building the network.

use std::path::Path;

use burn::module::Param;
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::config::PolicyConfig;
use crate::dataset::Stats;
use crate::model::{PolicyNet, floats};
use crate::policy::Policy;

const MAGIC: &[u8; 8] = b"RFPOLICY";
/// The format version this build writes and reads.
pub const FORMAT_VERSION: u8 = 4;
/// The largest file read (a policy of the default size is about 5 MB).
pub const MAX_FILE_LEN: u64 = 256 << 20;
const CRC: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);

#[derive(Serialize, Deserialize)]
struct Layer {
    fan_in: u32,
    fan_out: u32,
    /// `[fan_in][fan_out]`, burn's layout.
    weight: Vec<f32>,
    bias: Vec<f32>,
}

#[derive(Serialize, Deserialize)]
struct Body {
    task: String,
    relationships: u32,
    entity_classes: u32,
    config: PolicyConfig,
    stats: Stats,
    layers: Vec<Layer>,
}

/// The file's bytes for `policy`.
pub fn to_bytes(policy: &Policy) -> Vec<u8> {
    let layers = policy
        .net
        .layers()
        .into_iter()
        .map(|l| {
            let [fan_in, fan_out] = l.weight.val().dims();
            Layer {
                fan_in: fan_in as u32,
                fan_out: fan_out as u32,
                weight: floats(l.weight.val()),
                bias: l
                    .bias
                    .as_ref()
                    .map_or_else(|| vec![0.0; fan_out], |b| floats(b.val())),
            }
        })
        .collect();
    let body = Body {
        task: policy.task.clone(),
        relationships: policy.relationships as u32,
        entity_classes: policy.entity_classes as u32,
        config: policy.config.clone(),
        stats: policy.stats.clone(),
        layers,
    };
    let mut bytes = MAGIC.to_vec();
    bytes.push(FORMAT_VERSION);
    bytes.extend(postcard::to_allocvec(&body).expect("a policy serialises"));
    let crc = CRC.checksum(&bytes);
    bytes.extend(crc.to_le_bytes());
    bytes
}

/// A policy from the file's bytes, on `device`; `name` names the file in messages.
pub fn from_bytes(bytes: &[u8], name: &str, device: &Device) -> Result<Policy, String> {
    let bad = |what: String| format!("{name}: {what}");
    if bytes.len() < MAGIC.len() + 1 + 4 || &bytes[..MAGIC.len()] != MAGIC {
        return Err(bad(
            "not a policy file (no RFPOLICY header); write one with `rafail policy train`".into(),
        ));
    }
    let version = bytes[MAGIC.len()];
    if version != FORMAT_VERSION {
        return Err(bad(format!(
            "policy format version {version}; this build reads version {FORMAT_VERSION} (retrain with this build)"
        )));
    }
    let (content, stored) = bytes.split_at(bytes.len() - 4);
    let stored = u32::from_le_bytes(stored.try_into().expect("4 bytes"));
    if CRC.checksum(content) != stored {
        return Err(bad(
            "checksum mismatch: the file is damaged or truncated".into()
        ));
    }
    let body: Body = postcard::from_bytes(&content[MAGIC.len() + 1..])
        .map_err(|e| bad(format!("does not decode: {e}")))?;
    body.config.validate().map_err(&bad)?;
    if !body.stats.is_valid() {
        return Err(bad(
            "normalisation statistics are not finite and positive".into()
        ));
    }
    let relationships = body.relationships as usize;
    if relationships > 64 {
        return Err(bad(format!("{relationships} relationships; at most 64")));
    }
    let entity_classes = body.entity_classes as usize;
    if entity_classes > 256 || (entity_classes > 0) != body.config.entity_channels {
        return Err(bad(format!(
            "{entity_classes} segmentation classes with entity_channels = {}",
            body.config.entity_channels
        )));
    }
    let mut net = PolicyNet::new(&body.config, relationships, entity_classes, device);
    let expected = net.layers().len();
    if body.layers.len() != expected {
        return Err(bad(format!(
            "{} layers; its configuration has {expected}",
            body.layers.len()
        )));
    }
    for (i, (layer, stored)) in net.layers_mut().into_iter().zip(&body.layers).enumerate() {
        let [fan_in, fan_out] = layer.weight.val().dims();
        let shape_ok = stored.fan_in as usize == fan_in
            && stored.fan_out as usize == fan_out
            && stored.weight.len() == fan_in * fan_out
            && stored.bias.len() == fan_out;
        if !shape_ok {
            return Err(bad(format!(
                "layer {i} is {}x{} ({} weights, {} biases); its configuration says {fan_in}x{fan_out}",
                stored.fan_in,
                stored.fan_out,
                stored.weight.len(),
                stored.bias.len()
            )));
        }
        if let Some(v) = stored
            .weight
            .iter()
            .chain(&stored.bias)
            .find(|v| !v.is_finite())
        {
            return Err(bad(format!(
                "layer {i} holds a value that is not finite ({v})"
            )));
        }
        layer.weight = Param::from_tensor(Tensor::<2>::from_data(
            TensorData::new(stored.weight.clone(), [fan_in, fan_out]),
            device,
        ));
        layer.bias = Some(Param::from_tensor(Tensor::<1>::from_data(
            TensorData::new(stored.bias.clone(), [fan_out]),
            device,
        )));
    }
    Ok(Policy {
        task: body.task,
        relationships,
        entity_classes,
        config: body.config,
        stats: body.stats,
        net,
        device: device.clone(),
    })
}

/// Reads a policy file.
pub fn load(path: &Path, device: &Device) -> Result<Policy, String> {
    let name = path.display().to_string();
    let meta = std::fs::metadata(path).map_err(|e| format!("{name}: {e}"))?;
    if meta.len() > MAX_FILE_LEN {
        return Err(format!(
            "{name}: {} bytes; a policy file is at most {MAX_FILE_LEN}",
            meta.len()
        ));
    }
    let bytes = std::fs::read(path).map_err(|e| format!("{name}: {e}"))?;
    from_bytes(&bytes, &name, device)
}
