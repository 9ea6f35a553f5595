//! The Foxglove picture of each answer (`/evadrive/scene`, `foxglove.SceneUpdate`).
use std::time::{SystemTime, UNIX_EPOCH};

use evadrive_proto::foxglove as fx;
use evadrive_proto::planner as pb;

use crate::model::ServedModel;
use evadrive_engine::SceneResult;

use super::plan_record::{PlanRecord, SceneMeta};

fn timestamp(t: SystemTime) -> prost_types::Timestamp {
    let d = t.duration_since(UNIX_EPOCH).unwrap_or_default();
    prost_types::Timestamp {
        seconds: d.as_secs() as i64,
        nanos: d.subsec_nanos() as i32,
    }
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Option<fx::Color> {
    Some(fx::Color { r, g, b, a })
}

/// A line strip from the ego origin through `poses` (x, y, heading triples).
fn path_line(
    poses: &[f32],
    thickness: f64,
    c: Option<fx::Color>,
    from_origin: bool,
) -> fx::LinePrimitive {
    let mut points = Vec::new();
    if from_origin {
        points.push(fx::Point3 {
            x: 0.0,
            y: 0.0,
            z: 0.0,
        });
    }
    points.extend(poses.chunks_exact(3).map(|p| fx::Point3 {
        x: p[0] as f64,
        y: p[1] as f64,
        z: 0.0,
    }));
    fx::LinePrimitive {
        r#type: fx::line_primitive::Type::LineStrip as i32,
        pose: Some(identity()),
        thickness,
        scale_invariant: false,
        points,
        color: c,
        colors: Vec::new(),
        indices: Vec::new(),
    }
}

fn identity() -> fx::Pose {
    fx::Pose {
        position: Some(fx::Vector3 {
            x: 0.0,
            y: 0.0,
            z: 0.0,
        }),
        orientation: Some(fx::Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }),
    }
}

pub const FRAME: &str = "ego";
/// Colours of the picture (RGBA): final plan, last-round front members, other candidates,
/// the ego box, the driven history.
pub const FINAL_RGBA: [f64; 4] = [0.10, 0.75, 0.20, 1.0];
pub const FRONT_RGBA: [f64; 4] = [1.00, 0.55, 0.00, 0.9];
pub const OTHER_RGBA: [f64; 4] = [0.55, 0.55, 0.60, 0.45];
pub const EGO_RGBA: [f64; 4] = [0.20, 0.40, 1.00, 0.8];
pub const HISTORY_RGBA: [f64; 4] = [0.25, 0.25, 0.25, 0.9];

fn rgba(c: [f64; 4]) -> Option<fx::Color> {
    color(c[0], c[1], c[2], c[3])
}

/// The plan as a Foxglove scene in the ego frame (x forward, y left, metres): the final
/// trajectory, the last round's other front members, every other candidate, the history and
/// the ego box. Each update first deletes the previous picture.
pub(super) fn scene_update(
    dims: &ServedModel,
    r: &PlanRecord,
    meta: &SceneMeta,
    a: &SceneResult,
    req: &pb::PlanRequest,
    seq: u32,
) -> fx::SceneUpdate {
    let ts = Some(timestamp(r.arrival));
    let pose_len = dims.n_poses * 3;
    let last = a.rounds.last().expect("K >= 1");
    let traj = |n: usize| &last.candidates[n * pose_len..(n + 1) * pose_len];
    let entity = |id: &str| fx::SceneEntity {
        timestamp: ts,
        frame_id: FRAME.into(),
        id: id.into(),
        lifetime: None,
        frame_locked: false,
        metadata: Vec::new(),
        arrows: Vec::new(),
        cubes: Vec::new(),
        spheres: Vec::new(),
        cylinders: Vec::new(),
        lines: Vec::new(),
        triangles: Vec::new(),
        texts: Vec::new(),
        models: Vec::new(),
    };
    let kv = |k: &str, v: String| fx::KeyValuePair {
        key: k.into(),
        value: v,
    };
    let mut others = entity("candidates");
    let mut front = entity("front");
    for n in 0..dims.n_candidates {
        if n == a.final_index {
            continue;
        }
        if last.front.contains(&n) {
            front
                .lines
                .push(path_line(traj(n), 0.15, rgba(FRONT_RGBA), true));
            front.metadata.push(kv("index", n.to_string()));
        } else {
            others
                .lines
                .push(path_line(traj(n), 0.05, rgba(OTHER_RGBA), true));
        }
    }
    let mut fin = entity("final");
    fin.lines
        .push(path_line(&a.trajectory, 0.3, rgba(FINAL_RGBA), true));
    let fi = a.final_index;
    fin.metadata = vec![
        kv("request_id", req.request_id.clone()),
        kv("api", r.api.into()),
        kv("sequence", seq.to_string()),
        kv("final_index", fi.to_string()),
        kv(
            "final_rewards",
            format!("{:?}", &last.rewards[fi * 5..fi * 5 + 5]),
        ),
        kv("iterations", meta.iterations.to_string()),
        kv("guidance", meta.guidance.to_string()),
        kv("seed", meta.seed.to_string()),
    ];
    let end = a
        .trajectory
        .chunks_exact(3)
        .last()
        .unwrap_or(&[0.0, 0.0, 0.0]);
    fin.texts.push(fx::TextPrimitive {
        pose: Some(fx::Pose {
            position: Some(fx::Vector3 {
                x: end[0] as f64,
                y: end[1] as f64,
                z: 1.0,
            }),
            ..identity()
        }),
        billboard: true,
        font_size: 14.0,
        scale_invariant: true,
        color: rgba(FINAL_RGBA),
        text: format!("K={} M={} #{fi}", meta.iterations, meta.guidance),
    });
    let mut ego = entity("ego");
    ego.cubes.push(fx::CubePrimitive {
        pose: Some(fx::Pose {
            position: Some(fx::Vector3 {
                x: 0.0,
                y: 0.0,
                z: 0.75,
            }),
            ..identity()
        }),
        size: Some(fx::Vector3 {
            x: 4.5,
            y: 1.9,
            z: 1.5,
        }),
        color: rgba(EGO_RGBA),
    });
    let mut history = entity("history");
    history
        .lines
        .push(path_line(&meta.history, 0.1, rgba(HISTORY_RGBA), false));
    fx::SceneUpdate {
        deletions: vec![fx::SceneEntityDeletion {
            timestamp: ts,
            r#type: fx::scene_entity_deletion::Type::All as i32,
            id: String::new(),
        }],
        entities: vec![others, front, fin, history, ego],
    }
}
