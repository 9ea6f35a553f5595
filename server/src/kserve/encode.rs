//! Answers as KServe output tensors (the last round of each scene, batched).
use crate::model::ServedModel;

/// One output of the answer: little-endian bytes, row major.
pub struct OutputTensor {
    pub name: &'static str,
    pub datatype: &'static str,
    pub shape: Vec<i64>,
    pub bytes: Vec<u8>,
}

fn f32_bytes(v: impl IntoIterator<Item = f32>) -> Vec<u8> {
    v.into_iter().flat_map(f32::to_le_bytes).collect()
}

fn i32_bytes(v: impl IntoIterator<Item = i32>) -> Vec<u8> {
    v.into_iter().flat_map(i32::to_le_bytes).collect()
}

/// Every output of the answers, in [`OUTPUT_NAMES`](super::schema::OUTPUT_NAMES) order.
pub fn outputs(dims: &ServedModel, answers: &[evadrive_engine::SceneResult]) -> Vec<OutputTensor> {
    let b = answers.len() as i64;
    let (n, p) = (dims.n_candidates, dims.n_poses);
    fn last(a: &evadrive_engine::SceneResult) -> &evadrive_engine::RoundResult {
        a.rounds.last().expect("K >= 1")
    }
    let mut crowd = Vec::with_capacity(answers.len() * n);
    for a in answers {
        let r = last(a);
        let mut c = vec![0f32; n];
        for (&i, &d) in r.front.iter().zip(&r.crowding) {
            c[i] = d as f32;
        }
        crowd.extend(c);
    }
    vec![
        OutputTensor {
            name: "trajectory",
            datatype: "FP32",
            shape: vec![b, p as i64, 3],
            bytes: f32_bytes(answers.iter().flat_map(|a| a.trajectory.iter().copied())),
        },
        OutputTensor {
            name: "final_index",
            datatype: "INT32",
            shape: vec![b],
            bytes: i32_bytes(answers.iter().map(|a| a.final_index as i32)),
        },
        OutputTensor {
            name: "final_rewards",
            datatype: "FP32",
            shape: vec![b, 5],
            bytes: f32_bytes(answers.iter().flat_map(|a| {
                let i = a.final_index;
                last(a).rewards[i * 5..i * 5 + 5].iter().copied()
            })),
        },
        OutputTensor {
            name: "candidates",
            datatype: "FP32",
            shape: vec![b, n as i64, p as i64, 3],
            bytes: f32_bytes(
                answers
                    .iter()
                    .flat_map(|a| last(a).candidates.iter().copied()),
            ),
        },
        OutputTensor {
            name: "rewards",
            datatype: "FP32",
            shape: vec![b, n as i64, 5],
            bytes: f32_bytes(answers.iter().flat_map(|a| last(a).rewards.iter().copied())),
        },
        OutputTensor {
            name: "pareto_rank",
            datatype: "INT32",
            shape: vec![b, n as i64],
            bytes: i32_bytes(
                answers
                    .iter()
                    .flat_map(|a| last(a).ranks.iter().map(|&r| r as i32)),
            ),
        },
        OutputTensor {
            name: "crowding_distance",
            datatype: "FP32",
            shape: vec![b, n as i64],
            bytes: f32_bytes(crowd),
        },
    ]
}
