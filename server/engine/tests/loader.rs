//! Every refusal class of the model loader, on corrupted copies of models/tiny.

mod common;

use evadrive_engine::{LoadError, Model};
use safetensors::{tensor::TensorView, Dtype, SafeTensors};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

/// A fresh copy of models/tiny in a temporary folder.
fn tiny_copy() -> PathBuf {
    model_copy("tiny")
}

/// A fresh copy of models/`config` in a temporary folder.
fn model_copy(config: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let dir = std::env::temp_dir().join(format!(
        "evadrive-loader-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::SeqCst)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for f in ["manifest.json", "actor.safetensors", "critic.safetensors"] {
        std::fs::copy(common::model_dir(config).join(f), dir.join(f)).unwrap();
    }
    dir
}

type Entry = (String, Dtype, Vec<usize>, Vec<u8>);

/// Rewrites `file` after `edit` has changed its tensor list.
fn rewrite(dir: &Path, file: &str, edit: impl FnOnce(&mut Vec<Entry>)) {
    let path = dir.join(file);
    let bytes = std::fs::read(&path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let mut entries: Vec<Entry> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    edit(&mut entries);
    let views: Vec<(String, TensorView<'_>)> = entries
        .iter()
        .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    std::fs::write(&path, safetensors::serialize(views, None).unwrap()).unwrap();
}

fn edit_manifest(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let path = dir.join("manifest.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&path, v.to_string()).unwrap();
}

fn refuse(dir: &Path) -> LoadError {
    let e = Model::load(dir).expect_err("corrupted model must be refused");
    let _ = std::fs::remove_dir_all(dir);
    e
}

#[test]
fn intact_copy_loads() {
    let dir = tiny_copy();
    Model::load(&dir).expect("tiny loads");
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn missing_file() {
    let dir = tiny_copy();
    std::fs::remove_file(dir.join("critic.safetensors")).unwrap();
    let e = refuse(&dir);
    assert!(matches!(e, LoadError::MissingFile { .. }), "{e}");
    assert!(e.to_string().contains("critic.safetensors"), "{e}");
}

#[test]
fn unknown_format_and_version() {
    let dir = tiny_copy();
    edit_manifest(&dir, |m| m["format"] = "other-model".into());
    let e = refuse(&dir);
    assert!(
        matches!(e, LoadError::Format { .. }) && e.to_string().contains("manifest.json"),
        "{e}"
    );

    // A v1 manifest: the message names the file and both versions.
    let dir = tiny_copy();
    edit_manifest(&dir, |m| m["format_version"] = 1.into());
    let e = refuse(&dir);
    assert!(
        matches!(
            e,
            LoadError::Version {
                found: 1,
                expected: [2, 3, 4],
                ..
            }
        ),
        "{e}"
    );
    let msg = e.to_string();
    assert!(
        msg.contains("manifest.json: format_version 1, this engine reads 2, 3 and 4"),
        "{msg}"
    );

    let dir = tiny_copy();
    std::fs::write(dir.join("manifest.json"), "{not json").unwrap();
    assert!(matches!(refuse(&dir), LoadError::Manifest { .. }));

    let dir = tiny_copy();
    edit_manifest(&dir, |m| m["n_heads"] = 5.into());
    assert!(matches!(refuse(&dir), LoadError::Manifest { .. }));
}

#[test]
fn loop_fields() {
    let loads = |edit: &dyn Fn(&mut serde_json::Value)| {
        let dir = tiny_copy();
        edit_manifest(&dir, edit);
        let r = Model::load(&dir);
        let _ = std::fs::remove_dir_all(&dir);
        r
    };
    let bad = |edit: &dyn Fn(&mut serde_json::Value), what: &str| {
        let e = loads(edit).expect_err(what);
        assert!(
            matches!(e, LoadError::Manifest { .. }) && e.to_string().contains("manifest.json"),
            "{what}: {e}"
        );
        e.to_string()
    };
    let n = |m: &serde_json::Value| m["n_candidates"].as_u64().unwrap();
    bad(&|m| m["loop"] = "greedy".into(), "unknown loop");
    bad(
        &|m| {
            m.as_object_mut().unwrap().remove("loop");
        },
        "missing loop",
    );
    bad(
        &|m| {
            m.as_object_mut().unwrap().remove("n_elite");
        },
        "missing n_elite",
    );
    bad(&|m| m["tau_preference"] = 0.0.into(), "tau_preference 0");
    bad(
        &|m| m["tau_preference"] = (-1.0).into(),
        "negative tau_preference",
    );
    let msg = bad(
        &|m| {
            m["loop"] = "paper".into();
            m["n_elite"] = 2.into();
        },
        "paper with elites",
    );
    assert!(msg.contains("n_elite"), "{msg}");
    bad(
        &|m| {
            m["loop"] = "elitist".into();
            m["n_elite"] = 0.into();
        },
        "elitist without elites",
    );
    bad(
        &|m| {
            m["loop"] = "elitist".into();
            m["n_elite"] = n(m).into();
        },
        "elitist with E = N",
    );
    // Format 3's steps (models/README.md §6 step 2): only format 3 moves them, within [0, 1],
    // and only in the elitist loop.
    let steps = |m: &mut serde_json::Value, e: f64, o: f64| {
        m["format_version"] = 3.into();
        m["elite_step"] = e.into();
        m["offspring_step"] = o.into();
    };
    let msg = bad(
        &|m| {
            steps(m, 0.2, 0.2);
            m["format_version"] = 2.into();
        },
        "format 2 with steps",
    );
    assert!(msg.contains("need format_version 3"), "{msg}");
    let msg = bad(&|m| steps(m, 0.0, 1.0), "format 3 without steps");
    assert!(msg.contains("write 2"), "{msg}");
    let msg = bad(&|m| steps(m, -0.1, 1.0), "negative step");
    assert!(msg.contains("elite_step is -0.1"), "{msg}");
    let msg = bad(&|m| steps(m, 0.5, 1.5), "step above 1");
    assert!(msg.contains("offspring_step is 1.5"), "{msg}");
    let msg = bad(
        &|m| {
            steps(m, 0.2, 0.2);
            m["loop"] = "paper".into();
            m["n_elite"] = 0.into();
        },
        "paper loop with steps",
    );
    assert!(msg.contains("paper loop has no steps"), "{msg}");
    let m = loads(&|m| steps(m, 0.25, 0.5)).expect("format 3 with steps");
    assert_eq!(
        (m.manifest.elite_step, m.manifest.offspring_step),
        (0.25, 0.5)
    );
    // The boundaries are accepted.
    for (lp, e) in [
        ("paper", Some(0u64)),
        ("elitist", Some(1)),
        ("elitist", None),
    ] {
        let m = loads(&|m| {
            m["loop"] = lp.into();
            m["n_elite"] = e.unwrap_or(n(m) - 1).into();
        })
        .unwrap_or_else(|e| panic!("{lp}: {e}"));
        let want = e.map_or(m.manifest.n_candidates - 1, |e| e as usize);
        assert_eq!(m.manifest.n_elite, want);
    }
}

#[test]
fn missing_tensor() {
    let dir = tiny_copy();
    rewrite(&dir, "actor.safetensors", |t| {
        t.retain(|e| e.0 != "stage1.norm.bias")
    });
    let e = refuse(&dir);
    assert!(
        matches!(&e, LoadError::MissingTensor { tensor, .. } if tensor == "stage1.norm.bias"),
        "{e}"
    );
    assert!(e.to_string().contains("actor.safetensors"), "{e}");

    // The v2 conditioning tensors are required in both files.
    for (file, name) in [
        ("actor.safetensors", "anchor_init.round_embed"),
        ("actor.safetensors", "anchor_init.pref_embed.weight"),
        ("critic.safetensors", "pref_embed.bias"),
    ] {
        let dir = tiny_copy();
        rewrite(&dir, file, |t| t.retain(|e| e.0 != name));
        let e = refuse(&dir);
        assert!(
            matches!(&e, LoadError::MissingTensor { tensor, .. } if tensor == name)
                && e.to_string().contains(file),
            "{e}"
        );
    }
}

#[test]
fn extra_tensor() {
    let dir = tiny_copy();
    rewrite(&dir, "critic.safetensors", |t| {
        t.push(("mlp.4.weight".into(), Dtype::F32, vec![2], vec![0; 8]))
    });
    let e = refuse(&dir);
    assert!(
        matches!(&e, LoadError::ExtraTensor { tensor, .. } if tensor == "mlp.4.weight"),
        "{e}"
    );
    assert!(e.to_string().contains("critic.safetensors"), "{e}");
}

#[test]
fn wrong_shape() {
    let dir = tiny_copy();
    rewrite(&dir, "actor.safetensors", |t| {
        let e = t.iter_mut().find(|e| e.0 == "image_pos").unwrap();
        let n: usize = e.2.iter().product();
        e.2 = vec![n];
    });
    let e = refuse(&dir);
    assert!(
        matches!(&e, LoadError::Shape { tensor, .. } if tensor == "image_pos"),
        "{e}"
    );
}

#[test]
fn wrong_dtype() {
    let dir = tiny_copy();
    rewrite(&dir, "actor.safetensors", |t| {
        let e = t.iter_mut().find(|e| e.0 == "anchors").unwrap();
        e.3 =
            e.3.chunks_exact(4)
                .flat_map(|b| (f32::from_le_bytes(b.try_into().unwrap()) as f64).to_le_bytes())
                .collect();
        e.1 = Dtype::F64;
    });
    let e = refuse(&dir);
    assert!(
        matches!(&e, LoadError::Dtype { tensor, .. } if tensor == "anchors"),
        "{e}"
    );
}

#[test]
fn non_finite_value() {
    for bad in [f32::NAN, f32::INFINITY] {
        let dir = tiny_copy();
        rewrite(&dir, "critic.safetensors", |t| {
            let e = t.iter_mut().find(|e| e.0 == "mlp.0.weight").unwrap();
            e.3[12..16].copy_from_slice(&bad.to_le_bytes());
        });
        let e = refuse(&dir);
        assert!(
            matches!(&e, LoadError::NonFinite { tensor, index: 3, .. } if tensor == "mlp.0.weight"),
            "{e}"
        );
    }
}

#[test]
fn not_safetensors() {
    let dir = tiny_copy();
    std::fs::write(dir.join("actor.safetensors"), b"garbage").unwrap();
    let e = refuse(&dir);
    assert!(
        matches!(e, LoadError::Safetensors { .. }) && e.to_string().contains("actor.safetensors"),
        "{e}"
    );
}

#[test]
fn manifest_sizes_are_bounded() {
    for (field, value) in [
        ("d_model", 1u64 << 40),
        ("n_candidates", 257),
        ("n_image_tokens", 1 << 20),
        ("max_iterations", 17),
        ("n_stage1_layers", 1000),
        ("d_ffn", 0),
    ] {
        let dir = tiny_copy();
        edit_manifest(&dir, |m: &mut serde_json::Value| m[field] = value.into());
        let e = Model::load(&dir).expect_err(field);
        let _ = std::fs::remove_dir_all(&dir);
        let msg = e.to_string();
        assert!(
            msg.contains("manifest.json") && msg.contains(field),
            "{field}: {msg}"
        );
    }
}

/// models/gathered's content version as Python's `evadrive.export.content_version` computes it
/// (regenerate: `cd models && ../.venv/bin/python -c "from evadrive.export import
/// content_version; print(content_version('gathered'))"`): the weights, the steps and the
/// critic's declaration as canonical JSON.
const GATHERED_CONTENT_VERSION: &str = "sha256-643018522443fe4f";

#[test]
fn gathered_loads_with_pythons_content_version() {
    let m = Model::load(common::model_dir("gathered")).expect("gathered loads");
    assert_eq!(m.manifest.version, GATHERED_CONTENT_VERSION);
    let g = m.manifest.gather.as_ref().expect("the gather critic");
    assert_eq!((g.channels, g.rows, g.cols, g.patch), (3, 10, 4, [2, 2]));
    assert_eq!((g.feature_offset, g.origin, g.cell), (8, [0.0, -12.0], 4.0));
    assert_eq!(g.points.len(), 4);
    assert_eq!(m.critic["gather.weight"].shape, vec![6, 24, 12]);
    assert_eq!(
        m.critic["gather.traj.weight"].shape,
        vec![24, 3 * 6 + 3 * 3 + 8]
    );
    // The declaration counts: another cell size is another version (and so are other steps).
    let dir = model_copy("gathered");
    edit_manifest(&dir, |m| m["critic"]["raster"]["cell"] = 4.5.into());
    let other = Model::load(&dir).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    assert_ne!(other.manifest.version, GATHERED_CONTENT_VERSION);
    // Key order and spacing do not: the version hashes canonical JSON.
    let dir = model_copy("gathered");
    let text = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    std::fs::write(dir.join("manifest.json"), v.to_string()).unwrap();
    let same = Model::load(&dir).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(same.manifest.version, GATHERED_CONTENT_VERSION);
}

#[test]
fn canonical_json_spells_numbers_as_python() {
    // json.dumps([...], separators=(",", ":")) of the same numbers.
    let v: serde_json::Value = serde_json::from_str(
        "[1e16, 1e-5, 0.0001, 123456789012345680.0, 1.5, -0.0, 2.45, 1e22, 5e-324, \
         0.30000000000000004, 1234567890123456.0, 12345678901234567.0, -12.0, 3, \
         1.7976931348623157e308, {\"b\": 1, \"a\": [2.0]}]",
    )
    .unwrap();
    assert_eq!(
        evadrive_engine::manifest::canonical_json(&v),
        "[1e+16,1e-05,0.0001,1.2345678901234568e+17,1.5,-0.0,2.45,1e+22,5e-324,\
         0.30000000000000004,1234567890123456.0,1.2345678901234568e+16,-12.0,3,\
         1.7976931348623157e+308,{\"a\":[2.0],\"b\":1}]"
    );
}

/// Python's `config.check_gather` refusals, each naming the manifest.
#[test]
fn gather_declaration_refusals() {
    let load = |edit: &dyn Fn(&mut serde_json::Value)| {
        let dir = model_copy("gathered");
        edit_manifest(&dir, edit);
        let r = Model::load(&dir);
        let _ = std::fs::remove_dir_all(&dir);
        r
    };
    let bad = |edit: &dyn Fn(&mut serde_json::Value), want: &str| {
        let e = load(edit).expect_err(want);
        let msg = e.to_string();
        assert!(
            matches!(e, LoadError::Manifest { .. })
                && msg.contains("manifest.json")
                && msg.contains(want),
            "{want}: {msg}"
        );
    };
    bad(
        &|m| m["critic"]["kind"] = "attend".into(),
        "critic.kind must be one of",
    );
    bad(
        &|m| m["critic"]["extra"] = 1.into(),
        "critic must have exactly kind, raster and points",
    );
    bad(
        &|m| {
            m["critic"].as_object_mut().unwrap().remove("points");
        },
        "critic must have exactly kind, raster and points",
    );
    bad(
        &|m| {
            m["critic"]["raster"]
                .as_object_mut()
                .unwrap()
                .remove("cell");
        },
        "critic.raster must have exactly",
    );
    for (field, value) in [
        ("channels", serde_json::json!(0)),
        ("rows", serde_json::json!(10.0)),
        ("cols", serde_json::json!(-4)),
        ("patch", serde_json::json!([2])),
        ("patch", serde_json::json!([2, 0])),
        ("feature_offset", serde_json::json!("8")),
    ] {
        bad(
            &|m| m["critic"]["raster"][field] = value.clone(),
            "critic.raster channels, rows, cols, patch must be positive integers",
        );
    }
    bad(
        &|m| m["critic"]["raster"]["rows"] = 12.into(),
        "patches must tile the 10 image tokens",
    );
    bad(
        &|m| m["critic"]["raster"]["patch"] = serde_json::json!([2, 4]),
        "patches must tile the 10 image tokens",
    );
    bad(
        &|m| m["critic"]["raster"]["feature_offset"] = 9.into(),
        "exceeds d_image 20",
    );
    for (field, value) in [
        ("origin", serde_json::json!([0.0])),
        ("origin", serde_json::json!([0.0, "x"])),
        ("cell", serde_json::json!(0.0)),
        ("cell", serde_json::json!(-4.0)),
    ] {
        bad(
            &|m| m["critic"]["raster"][field] = value.clone(),
            "origin must be two finite numbers and cell positive",
        );
    }
    for points in [
        serde_json::json!([]),
        serde_json::json!([[0.0, 0.0, 1.0]]),
        serde_json::json!([[0.0, null]]),
        serde_json::json!(vec![[0.0, 0.0]; 65]),
    ] {
        bad(
            &|m| m["critic"]["points"] = points.clone(),
            "critic.points must be 1 to 64 pairs of finite numbers",
        );
    }
    // Format 4 holds the critic and the steps; formats 2 and 3 hold no critic.
    bad(
        &|m| {
            m.as_object_mut().unwrap().remove("critic");
        },
        "missing field critic",
    );
    for step in ["elite_step", "offspring_step"] {
        bad(
            &|m| {
                m.as_object_mut().unwrap().remove(step);
            },
            &format!("missing field {step}"),
        );
    }
    bad(&|m| m["format_version"] = 3.into(), "unknown field critic");
    // Format 4 with format 2's steps (0, 1) is allowed.
    let m = load(&|m| {
        m["elite_step"] = 0.0.into();
        m["offspring_step"] = 1.0.into();
    })
    .expect("format 4 with the steps (0, 1)");
    assert!(!m.manifest.stepped());
}

#[test]
fn gather_tensors_are_checked() {
    let dir = model_copy("gathered");
    rewrite(&dir, "critic.safetensors", |t| {
        t.retain(|e| e.0 != "gather.time_embed")
    });
    let e = refuse(&dir);
    assert!(
        matches!(&e, LoadError::MissingTensor { tensor, .. } if tensor == "gather.time_embed")
            && e.to_string().contains("critic.safetensors"),
        "{e}"
    );
    // A pooled-critic model with a gather tensor: extra.
    let dir = tiny_copy();
    rewrite(&dir, "critic.safetensors", |t| {
        t.push(("gather.mlp.bias".into(), Dtype::F32, vec![24], vec![0; 96]))
    });
    let e = refuse(&dir);
    assert!(
        matches!(&e, LoadError::ExtraTensor { tensor, .. } if tensor == "gather.mlp.bias"),
        "{e}"
    );
    // gather.weight's last axis is Q C: one more point is a wrong shape.
    let dir = model_copy("gathered");
    edit_manifest(&dir, |m| {
        m["critic"]["points"]
            .as_array_mut()
            .unwrap()
            .push(serde_json::json!([1.0, 1.0]))
    });
    let e = refuse(&dir);
    assert!(
        matches!(&e, LoadError::Shape { tensor, .. } if tensor == "gather.weight"),
        "{e}"
    );
}
