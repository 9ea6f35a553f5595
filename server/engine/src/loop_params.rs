//! What the multi-round loop needs of the model, read once from it: sizes, the loop kind and its
//! constants, and the round-0 anchor vocabulary (shared by `multi_round` and the backends that
//! run the whole loop themselves).

use crate::manifest::Loop;
use crate::weights::Model;

/// The loop's view of the model: sizes, the loop and its constants, and the round-0 anchor
/// vocabulary.
#[derive(Debug, Clone)]
pub struct LoopParams {
    pub n_candidates: usize,
    pub n_poses: usize,
    pub tau: f64,
    pub loop_kind: Loop,
    /// `E` (0 in the paper loop).
    pub n_elite: usize,
    /// `tau_w`.
    pub tau_preference: f64,
    /// `anchors [N, P, 3]`, metric.
    pub vocabulary: Vec<f32>,
}

impl LoopParams {
    pub fn new(model: &Model) -> LoopParams {
        let m = &model.manifest;
        LoopParams {
            n_candidates: m.n_candidates,
            n_poses: m.n_poses,
            tau: m.tau,
            loop_kind: m.loop_kind,
            n_elite: m.n_elite,
            tau_preference: m.tau_preference,
            vocabulary: model.actor("anchors").to_vec(),
        }
    }
}
