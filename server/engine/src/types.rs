//! What a caller sends and gets back, per scene.

use crate::manifest::O;

/// One scene of a planning request (models/README.md §1).
#[derive(Debug, Clone, PartialEq)]
pub struct SceneRequest {
    /// `[E]`: command one-hot, velocity, acceleration; raw.
    pub ego_status: Vec<f32>,
    /// `[M_h, 3]` past poses, oldest first, metric, ego frame.
    pub history: Vec<f32>,
    /// `[L, D_f]` image-backbone tokens.
    pub image_features: Vec<f32>,
    /// `w` over NC, DAC, EP, TTC, C; `w_i >= 0`, not all 0.
    pub preference: [f32; O],
    /// `K`, 1..=max_iterations.
    pub iterations: usize,
    /// `M`, 1..=N.
    pub guidance: usize,
    pub seed: u64,
}

/// One round `t` of one scene.
#[derive(Debug, Clone, PartialEq)]
pub struct RoundResult {
    /// Anchor poses fed to the actor `[N, P, 3]`, metric.
    pub anchors: Vec<f32>,
    /// Diffusion noise `eps [N, P, 3]` drawn for this round.
    pub noise: Vec<f32>,
    /// Stage-I poses `Y1 [N, P, 3]`, normalised coordinates.
    pub stage1_poses: Vec<f32>,
    /// Candidates `T_pred [N, P, 3]`, metric.
    pub candidates: Vec<f32>,
    /// Rewards `r [N, 5]`.
    pub rewards: Vec<f32>,
    /// 1-based non-dominated rank of every candidate `[N]`.
    pub ranks: Vec<u32>,
    /// Pareto front `P_t`, ascending candidate index.
    pub front: Vec<usize>,
    /// Crowding distance of each front member (same order as `front`).
    pub crowding: Vec<f64>,
    /// Guidance draws `g [M]` (candidate indices); empty in the last round.
    pub guidance: Vec<usize>,
    /// Elites `e [E']` (candidate indices, best `w . r` first) carried into the next round;
    /// empty in the paper loop and in the last round.
    pub elites: Vec<usize>,
}

/// The answer for one scene.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneResult {
    pub rounds: Vec<RoundResult>,
    /// Index of the chosen candidate in the last round.
    pub final_index: usize,
    /// Its trajectory `[P, 3]`, metric.
    pub trajectory: Vec<f32>,
}
