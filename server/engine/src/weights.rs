//! Loading a model folder (models/README.md §8, §10): manifest plus the actor's and the critic's
//! safetensors, checked tensor by tensor against the shapes the manifest implies.

use crate::error::LoadError;
use crate::manifest::{Gather, Manifest, FORMAT, FORMAT_VERSIONS, GATHER_FORMAT_VERSION, O};
use safetensors::{Dtype, SafeTensors};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

pub const MANIFEST_FILE: &str = "manifest.json";
pub const ACTOR_FILE: &str = "actor.safetensors";
pub const CRITIC_FILE: &str = "critic.safetensors";

/// A float32 tensor, row-major.
#[derive(Debug, Clone)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// A verified model: every tensor present, float32, of the expected shape, finite.
#[derive(Debug, Clone)]
pub struct Model {
    /// The folder it was read from (only names files in errors).
    pub folder: PathBuf,
    pub manifest: Manifest,
    pub actor: BTreeMap<String, Tensor>,
    pub critic: BTreeMap<String, Tensor>,
}

impl Model {
    /// Actor tensor by name (present: the loader checked the set).
    pub fn actor(&self, name: &str) -> &[f32] {
        &self.actor[name].data
    }
    /// Critic tensor by name.
    pub fn critic(&self, name: &str) -> &[f32] {
        &self.critic[name].data
    }

    /// Reads and verifies `folder`.
    pub fn load(folder: impl AsRef<Path>) -> Result<Model, LoadError> {
        let folder = folder.as_ref();
        let (m, a, c) = (
            folder.join(MANIFEST_FILE),
            folder.join(ACTOR_FILE),
            folder.join(CRITIC_FILE),
        );
        Model::from_bytes(folder, &read_bytes(&m)?, &read_bytes(&a)?, &read_bytes(&c)?)
    }

    /// Verifies a model held in memory (e.g. one embedded in a binary) with the same checks as
    /// [`Model::load`]; `folder` only names the files in errors.
    pub fn from_bytes(
        folder: &Path,
        manifest: &[u8],
        actor: &[u8],
        critic: &[u8],
    ) -> Result<Model, LoadError> {
        let mut manifest = read_manifest(&folder.join(MANIFEST_FILE), manifest)?;
        if manifest.version.is_empty() {
            let steps = manifest.version_steps();
            let declared = manifest.version_critic();
            manifest.version = crate::manifest::content_version(actor, critic, steps, declared);
        }
        let (actor_shapes, critic_shapes) = expected_tensors(&manifest);
        let actor = read_tensors(&folder.join(ACTOR_FILE), actor, &actor_shapes)?;
        let critic = read_tensors(&folder.join(CRITIC_FILE), critic, &critic_shapes)?;
        Ok(Model {
            folder: folder.into(),
            manifest,
            actor,
            critic,
        })
    }
}

fn read_bytes(file: &Path) -> Result<Vec<u8>, LoadError> {
    std::fs::read(file).map_err(|source| {
        if source.kind() == std::io::ErrorKind::NotFound {
            LoadError::MissingFile { file: file.into() }
        } else {
            LoadError::Io {
                file: file.into(),
                source,
            }
        }
    })
}

fn read_manifest(file: &Path, bytes: &[u8]) -> Result<Manifest, LoadError> {
    let bad = |reason: String| LoadError::Manifest {
        file: file.into(),
        reason,
    };
    // Format and version first, so a future format is named as such, not as a schema error.
    let value: serde_json::Value = serde_json::from_slice(bytes).map_err(|e| bad(e.to_string()))?;
    let format = value.get("format").and_then(|v| v.as_str()).unwrap_or("");
    if format != FORMAT {
        return Err(LoadError::Format {
            file: file.into(),
            found: format.to_string(),
            expected: FORMAT,
        });
    }
    let version = value.get("format_version").and_then(|v| v.as_u64());
    if !version.is_some_and(|v| FORMAT_VERSIONS.contains(&v)) {
        return Err(LoadError::Version {
            file: file.into(),
            found: version.unwrap_or(0),
            expected: &FORMAT_VERSIONS,
        });
    }
    if version == Some(GATHER_FORMAT_VERSION) {
        // Format 4 always writes the steps; serde's defaults are format 2's.
        for field in ["elite_step", "offspring_step"] {
            if value.get(field).is_none() {
                return Err(bad(format!("missing field {field} (format_version 4)")));
            }
        }
    }
    let mut manifest: Manifest = serde_json::from_value(value).map_err(|e| bad(e.to_string()))?;
    manifest.check().map_err(bad)?;
    if let Some(c) = &manifest.critic_json {
        let g = Gather::parse(c, manifest.n_image_tokens, manifest.d_image).map_err(bad)?;
        manifest.gather = Some(g);
    }
    Ok(manifest)
}

fn read_tensors(
    file: &Path,
    bytes: &[u8],
    expected: &BTreeMap<String, Vec<usize>>,
) -> Result<BTreeMap<String, Tensor>, LoadError> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| LoadError::Safetensors {
        file: file.into(),
        reason: e.to_string(),
    })?;
    let found: BTreeSet<String> = st.names().into_iter().map(String::from).collect();
    let f = || PathBuf::from(file);
    if let Some(name) = expected.keys().find(|n| !found.contains(*n)) {
        return Err(LoadError::MissingTensor {
            file: f(),
            tensor: name.clone(),
        });
    }
    if let Some(name) = found.iter().find(|n| !expected.contains_key(*n)) {
        return Err(LoadError::ExtraTensor {
            file: f(),
            tensor: name.clone(),
        });
    }
    let mut out = BTreeMap::new();
    for (name, shape) in expected {
        let view = st.tensor(name).map_err(|e| LoadError::Safetensors {
            file: f(),
            reason: e.to_string(),
        })?;
        if view.dtype() != Dtype::F32 {
            return Err(LoadError::Dtype {
                file: f(),
                tensor: name.clone(),
                found: format!("{:?}", view.dtype()),
            });
        }
        if view.shape() != shape.as_slice() {
            return Err(LoadError::Shape {
                file: f(),
                tensor: name.clone(),
                found: view.shape().to_vec(),
                expected: shape.clone(),
            });
        }
        let data: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        if let Some(index) = data.iter().position(|v| !v.is_finite()) {
            return Err(LoadError::NonFinite {
                file: f(),
                tensor: name.clone(),
                index,
            });
        }
        out.insert(
            name.clone(),
            Tensor {
                shape: shape.clone(),
                data,
            },
        );
    }
    Ok(out)
}

/// The tensor names and shapes of §10, derived from the manifest: (actor, critic).
pub fn expected_tensors(
    m: &Manifest,
) -> (BTreeMap<String, Vec<usize>>, BTreeMap<String, Vec<usize>>) {
    let (d, f, n, p, mh, l) = (
        m.d_model,
        m.d_ffn,
        m.n_candidates,
        m.n_poses,
        m.n_history,
        m.n_image_tokens,
    );
    let mut a = BTreeMap::new();
    let put = |map: &mut BTreeMap<String, Vec<usize>>, name: String, shape: Vec<usize>| {
        map.insert(name, shape);
    };
    let linear = |map: &mut BTreeMap<String, Vec<usize>>, name: &str, inp: usize, out: usize| {
        map.insert(format!("{name}.weight"), vec![out, inp]);
        map.insert(format!("{name}.bias"), vec![out]);
    };
    let norm = |map: &mut BTreeMap<String, Vec<usize>>, name: &str| {
        map.insert(format!("{name}.weight"), vec![d]);
        map.insert(format!("{name}.bias"), vec![d]);
    };
    let attn = |map: &mut BTreeMap<String, Vec<usize>>, prefix: &str| {
        for x in ["q", "k", "v", "o"] {
            linear(map, &format!("{prefix}.attn.{x}"), d, d);
        }
    };
    linear(&mut a, "image_proj", m.d_image, d);
    put(&mut a, "image_pos".into(), vec![l, d]);
    linear(&mut a, "history_embed", 3, d);
    put(&mut a, "history_pos".into(), vec![mh, d]);
    put(&mut a, "anchors".into(), vec![n, p, 3]);
    linear(&mut a, "anchor_init.pose_embed", 3, d);
    linear(&mut a, "anchor_init.ego_embed", m.d_ego, d);
    linear(&mut a, "anchor_init.mlp.0", 2 * d, d);
    linear(&mut a, "anchor_init.mlp.2", d, d);
    put(&mut a, "anchor_init.time_embed".into(), vec![p, d]);
    // v2: the per-scene, per-round term c_t = pref_embed(wbar) + round_embed[t].
    linear(&mut a, "anchor_init.pref_embed", O, d);
    put(
        &mut a,
        "anchor_init.round_embed".into(),
        vec![m.max_iterations, d],
    );
    for i in 0..m.n_stage1_layers {
        let pre = format!("stage1.layers.{i}");
        norm(&mut a, &format!("{pre}.norm1"));
        attn(&mut a, &pre);
        norm(&mut a, &format!("{pre}.norm2"));
        linear(&mut a, &format!("{pre}.ffn.0"), d, f);
        linear(&mut a, &format!("{pre}.ffn.2"), f, d);
    }
    norm(&mut a, "stage1.norm");
    linear(&mut a, "stage1.pose_head", d, 3);
    linear(&mut a, "stage2.time_mlp.0", d, d);
    linear(&mut a, "stage2.time_mlp.2", d, d);
    linear(&mut a, "stage2.pose_embed", 3, d);
    put(&mut a, "stage2.pose_pos".into(), vec![p, d]);
    norm(&mut a, "stage2.cross.norm");
    attn(&mut a, "stage2.cross");
    for i in 0..m.n_decoder_layers {
        let pre = format!("stage2.decoder.{i}");
        norm(&mut a, &format!("{pre}.norm1"));
        attn(&mut a, &pre);
        norm(&mut a, &format!("{pre}.norm2"));
        linear(&mut a, &format!("{pre}.ffn.0"), d, f);
        linear(&mut a, &format!("{pre}.ffn.2"), f, d);
    }
    norm(&mut a, "stage2.norm");
    linear(&mut a, "stage2.head.0", d, d);
    linear(&mut a, "stage2.head.2", d, 3);

    let mut c = BTreeMap::new();
    linear(&mut c, "mlp.0", d, m.d_critic);
    linear(&mut c, "mlp.2", m.d_critic, O);
    linear(&mut c, "pref_embed", O, m.d_critic);
    if let Some(g) = &m.gather {
        // §5b: the gather branch, beside §5's tensors.
        let dc = m.d_critic;
        put(&mut c, "gather.weight".into(), vec![p, dc, g.width()]);
        linear(&mut c, "gather.pose_embed", 3, dc);
        put(&mut c, "gather.time_embed".into(), vec![p, dc]);
        linear(&mut c, "gather.mlp", dc, dc);
        linear(&mut c, "gather.out", dc, dc);
        linear(&mut c, "gather.traj", 3 * p + 3 * mh + m.d_ego, dc);
    }
    (a, c)
}
