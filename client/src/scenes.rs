//! Scene sources: a model's default scene set (safetensors) and JSON scene files.
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use evadrive_proto::planner as pb;
use evadrive_proto::wire;

/// A scene and where it came from.
#[derive(Clone, Debug)]
pub struct NamedScene {
    pub name: String,
    pub scene: pb::Scene,
}

/// The folder of a model's default scene set: `$EVADRIVE_SCENES`, else, under `models/` in the
/// current directory or else in this source tree, `models/scenes` where it holds
/// `<model>.safetensors` (the demo model's held-out scenes), else `models/golden` (the golden
/// scenes of `tiny` and `paper`).
pub fn default_scene_dir(model: &str) -> PathBuf {
    if let Ok(d) = std::env::var("EVADRIVE_SCENES") {
        return PathBuf::from(d);
    }
    let file = format!("{model}.safetensors");
    let roots = [
        PathBuf::from("models"),
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models"),
    ];
    for root in roots.iter().filter(|r| r.is_dir()) {
        for sub in ["scenes", "golden"] {
            if root.join(sub).join(&file).is_file() {
                return root.join(sub);
            }
        }
    }
    roots
        .into_iter()
        .find(|r| r.is_dir())
        .unwrap_or_else(|| PathBuf::from("models"))
        .join("golden")
}

/// The default scenes for a model: `scene.{s}.{ego_status,history,image_features}` of
/// `<dir>/<model>.safetensors` (models/scenes/demo.safetensors holds the demo model's held-out
/// scenes; other tensors of the file, such as `scene.{s}.world_index`, are ignored).
pub fn default_scenes(dir: &Path, model: &str) -> Result<Vec<NamedScene>> {
    let path = dir.join(format!("{model}.safetensors"));
    let bytes = std::fs::read(&path).with_context(|| {
        format!(
            "no default scenes for model {model:?}: reading {} (set EVADRIVE_SCENES or --scenes)",
            path.display()
        )
    })?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .with_context(|| format!("{} is not a safetensors file", path.display()))?;
    let floats = |name: &str| -> Result<(Vec<f32>, Vec<usize>)> {
        let t = st
            .tensor(name)
            .with_context(|| format!("{} lacks {name}", path.display()))?;
        if t.dtype() != safetensors::Dtype::F32 {
            bail!("{name} in {} is {:?}, not F32", path.display(), t.dtype());
        }
        let v = t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        Ok((v, t.shape().to_vec()))
    };
    let mut out = Vec::new();
    for s in 0.. {
        if st.tensor(&format!("scene.{s}.ego_status")).is_err() {
            break;
        }
        let (ego, _) = floats(&format!("scene.{s}.ego_status"))?;
        let (history, _) = floats(&format!("scene.{s}.history"))?;
        let (img, shape) = floats(&format!("scene.{s}.image_features"))?;
        if shape.len() != 2 {
            bail!("scene.{s}.image_features has shape {shape:?}, not [tokens, channels]");
        }
        out.push(NamedScene {
            name: format!("{model}:{s}"),
            scene: wire::scene(ego, history, shape[0], shape[1], &img),
        });
    }
    if out.is_empty() {
        bail!("{} holds no scene.N.* tensors", path.display());
    }
    Ok(out)
}

fn json_floats(v: &serde_json::Value, what: &str) -> Result<(Vec<f32>, Vec<usize>)> {
    fn walk(
        v: &serde_json::Value,
        depth: usize,
        out: &mut Vec<f32>,
        shape: &mut Vec<usize>,
    ) -> Result<()> {
        match v {
            serde_json::Value::Array(a) => {
                if shape.len() == depth {
                    shape.push(a.len());
                } else if shape[depth] != a.len() {
                    bail!("ragged array");
                }
                for x in a {
                    walk(x, depth + 1, out, shape)?;
                }
                Ok(())
            }
            serde_json::Value::Number(n) => {
                out.push(n.as_f64().ok_or_else(|| anyhow!("not a number"))? as f32);
                Ok(())
            }
            _ => bail!("expected numbers or arrays of numbers"),
        }
    }
    let mut out = Vec::new();
    let mut shape = Vec::new();
    walk(v, 0, &mut out, &mut shape).with_context(|| format!("field {what}"))?;
    Ok((out, shape))
}

/// A scene from JSON: `{"ego_status": [8], "history": [[x, y, heading], ...],
/// "image_features": [[...], ...]}` (nested or flat arrays; a flat `image_features` needs
/// `"tokens"`).
pub fn json_scene(path: &Path) -> Result<NamedScene> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
    let get = |k: &str| {
        v.get(k)
            .ok_or_else(|| anyhow!("{} lacks {k:?}", path.display()))
    };
    let (ego, _) = json_floats(get("ego_status")?, "ego_status")?;
    let (history, _) = json_floats(get("history")?, "history")?;
    let (img, shape) = json_floats(get("image_features")?, "image_features")?;
    let (tokens, channels) = match (shape.as_slice(), v.get("tokens").and_then(|t| t.as_u64())) {
        ([t, c], _) => (*t, *c),
        ([n], Some(t)) if t > 0 && *n as u64 % t == 0 => (t as usize, *n / t as usize),
        _ => bail!(
            "{}: image_features must be [tokens][channels], or flat with \"tokens\"",
            path.display()
        ),
    };
    Ok(NamedScene {
        name: path.display().to_string(),
        scene: wire::scene(ego, history, tokens, channels, &img),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn golden() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/golden")
    }

    #[test]
    fn default_scenes_have_the_model_sizes() {
        let s = default_scenes(&golden(), "tiny").unwrap();
        assert_eq!(s.len(), 3);
        let img = s[0].scene.image_features.as_ref().unwrap();
        assert_eq!((img.tokens, img.channels), (10, 20));
        assert_eq!(img.data.len(), 10 * 20 * 4);
        assert_eq!(s[0].scene.ego_status.len(), 8);
        assert_eq!(s[0].scene.history.len(), 9);
        let demo = default_scenes(&default_scene_dir("demo"), "demo").unwrap();
        assert_eq!(demo.len(), 100);
        let img = demo[0].scene.image_features.as_ref().unwrap();
        assert_eq!((img.tokens, img.channels), (32, 800));
        assert_eq!(demo[0].scene.history.len(), 12);
        assert!(default_scene_dir("tiny").ends_with("golden"));
        let err = default_scenes(&golden(), "nope").unwrap_err().to_string();
        assert!(
            err.contains("no default scenes for model \"nope\""),
            "{err}"
        );
    }

    #[test]
    fn json_scenes_nested_and_flat() {
        let dir = std::env::temp_dir().join(format!("evadrive-client-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.json");
        std::fs::write(
            &p,
            r#"{"ego_status":[0,1,0,0,8,0,0,0],"history":[[-4,0,0],[0,0,0]],
                "image_features":[[1,2,3],[4,5,6]]}"#,
        )
        .unwrap();
        let s = json_scene(&p).unwrap().scene;
        assert_eq!(s.history, vec![-4.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let img = s.image_features.unwrap();
        assert_eq!((img.tokens, img.channels), (2, 3));
        std::fs::write(
            &p,
            r#"{"ego_status":[0],"history":[0,0,0],"image_features":[1,2,3,4,5,6],"tokens":3}"#,
        )
        .unwrap();
        let img = json_scene(&p).unwrap().scene.image_features.unwrap();
        assert_eq!((img.tokens, img.channels), (3, 2));
        std::fs::write(
            &p,
            r#"{"ego_status":[0],"history":[[0,0],[1]],"image_features":[]}"#,
        )
        .unwrap();
        assert!(json_scene(&p).unwrap_err().to_string().contains("history"));
    }
}
