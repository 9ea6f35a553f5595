//! The model folder's `manifest.json` (models/README.md §8).

use serde::Deserialize;
use std::collections::BTreeMap;

/// The only format this engine reads.
pub const FORMAT: &str = "evadrive-model";
/// The format versions this engine reads: 3 adds the elitist loop's steps (models/README.md §6
/// step 2); a format-2 manifest has none and runs with (`elite_step`, `offspring_step`) = (0, 1).
pub const FORMAT_VERSIONS: [u64; 2] = [2, STEPPED_FORMAT_VERSION];
/// The version whose manifests carry the steps.
pub const STEPPED_FORMAT_VERSION: u64 = 3;
/// Objective order of every reward vector (§5).
pub const OBJECTIVES: [&str; 5] = ["NC", "DAC", "EP", "TTC", "C"];
/// Number of objectives `O`.
pub const O: usize = 5;
/// The most rounds a manifest may allow.
pub const MAX_ITERATIONS: usize = 16;

#[derive(Debug, Clone, Deserialize)]
pub struct Diffusion {
    pub schedule: String,
    pub train_steps: u64,
    pub beta_start: f64,
    pub beta_end: f64,
    /// `t`, the 0-based truncation step.
    pub step: u64,
    /// `sqrt(abar_t)`.
    pub c_a: f64,
    /// `sqrt(1 - abar_t)`.
    pub c_s: f64,
}

/// Which multi-round loop the model was trained for (models/README.md §4-§6).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Loop {
    /// Carries the `n_elite` best front members into the next round; preference-aware guidance.
    Elitist,
    /// The paper's Algorithm 1 as written (README §6).
    Paper,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub format_version: u64,
    pub name: String,
    pub d_model: usize,
    pub n_heads: usize,
    pub d_ffn: usize,
    pub n_candidates: usize,
    pub n_poses: usize,
    pub n_history: usize,
    pub n_image_tokens: usize,
    pub d_image: usize,
    pub d_ego: usize,
    pub n_stage1_layers: usize,
    pub n_decoder_layers: usize,
    pub d_critic: usize,
    pub objectives: Vec<String>,
    pub pose_offset: [f64; 3],
    pub pose_scale: [f64; 3],
    pub layer_norm_eps: f64,
    pub diffusion: Diffusion,
    pub tau: f64,
    /// The manifest's `loop` (a Rust keyword).
    #[serde(rename = "loop")]
    pub loop_kind: Loop,
    /// `E`: elites carried per round (0 in the paper loop).
    pub n_elite: usize,
    /// `tau_w`, the temperature of the elitist guidance's preference term.
    pub tau_preference: f64,
    /// Step 2 of round `t >= 1`: an elite slot's rows are `(1 - a) parent + a refined` with this
    /// `a` (format 3; 0, the elite unchanged, in format 2).
    #[serde(default)]
    pub elite_step: f64,
    /// The same for the slots refined from the guidance draws (format 3; 1 in format 2).
    #[serde(default = "one")]
    pub offspring_step: f64,
    pub default_iterations: usize,
    pub max_iterations: usize,
    pub default_guidance: usize,
    #[serde(default)]
    pub presets: BTreeMap<String, [f64; 5]>,
    /// The manifest's optional `version`; when it has none the loader fills in
    /// [`content_version`] of the weight files, so every loaded model has one.
    #[serde(default)]
    pub version: String,
}

fn one() -> f64 {
    1.0
}

/// Longest accepted explicit `version`.
pub const MAX_VERSION_LEN: usize = 128;

/// `sha256-` and the first 16 hex digits of SHA-256 over `actor.safetensors` then
/// `critic.safetensors`, then, for a format-3 manifest, its `elite_step` and `offspring_step` as
/// little-endian float64 (models/README.md §8): equal weights and loop, equal version, whatever
/// the folder is called.
pub fn content_version(actor: &[u8], critic: &[u8], steps: Option<[f64; 2]>) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new().chain_update(actor).chain_update(critic);
    for v in steps.into_iter().flatten() {
        h.update(v.to_le_bytes());
    }
    let digest = h.finalize();
    let hex: String = digest[..8].iter().map(|b| format!("{b:02x}")).collect();
    format!("sha256-{hex}")
}

impl Manifest {
    /// Checks what the format promises beyond the JSON's types; the message names the field.
    pub fn check(&self) -> Result<(), String> {
        if self.version.len() > MAX_VERSION_LEN
            || !self.version.chars().all(|c| c.is_ascii_graphic())
        {
            return Err(format!(
                "version: at most {MAX_VERSION_LEN} printable ASCII characters without spaces"
            ));
        }
        // Upper bounds far above any real head (paper: d 256, N 64, L 256) keep a hostile or
        // corrupt manifest from overflowing size arithmetic or asking for absurd allocations;
        // N also bounds the device Pareto step's workgroup arrays.
        let sized = [
            ("d_model", self.d_model, 4096),
            ("n_heads", self.n_heads, 64),
            ("d_ffn", self.d_ffn, 16384),
            ("n_candidates", self.n_candidates, 256),
            ("n_poses", self.n_poses, 64),
            ("n_history", self.n_history, 64),
            ("n_image_tokens", self.n_image_tokens, 4096),
            ("d_image", self.d_image, 8192),
            ("d_ego", self.d_ego, 64),
            ("d_critic", self.d_critic, 4096),
            ("max_iterations", self.max_iterations, MAX_ITERATIONS),
        ];
        for (name, v, max) in sized {
            if v == 0 || v > max {
                return Err(format!("{name} is {v}, must be in 1..={max}"));
            }
        }
        for (name, v) in [
            ("n_stage1_layers", self.n_stage1_layers),
            ("n_decoder_layers", self.n_decoder_layers),
        ] {
            if v > 32 {
                return Err(format!("{name} is {v}, at most 32"));
            }
        }
        if self.d_model % self.n_heads != 0 {
            return Err(format!(
                "d_model {} is not a multiple of n_heads {}",
                self.d_model, self.n_heads
            ));
        }
        if self.d_model % 2 != 0 {
            return Err("d_model must be even (sinusoidal timestep embedding)".into());
        }
        if self.objectives != OBJECTIVES {
            return Err(format!(
                "objectives must be {OBJECTIVES:?}, found {:?}",
                self.objectives
            ));
        }
        let finite = [
            ("layer_norm_eps", self.layer_norm_eps),
            ("tau", self.tau),
            ("tau_preference", self.tau_preference),
            ("diffusion.c_a", self.diffusion.c_a),
            ("diffusion.c_s", self.diffusion.c_s),
        ];
        for (name, v) in finite {
            if !v.is_finite() {
                return Err(format!("{name} is not finite"));
            }
        }
        if self.tau <= 0.0 {
            return Err("tau must be positive".into());
        }
        if self.tau_preference <= 0.0 {
            return Err("tau_preference must be positive".into());
        }
        self.check_steps()?;
        match self.loop_kind {
            Loop::Paper if self.n_elite != 0 => {
                return Err(format!(
                    "the paper loop needs n_elite = 0, found {}",
                    self.n_elite
                ))
            }
            Loop::Elitist if self.n_elite == 0 || self.n_elite >= self.n_candidates => {
                return Err(format!(
                    "the elitist loop needs n_elite in 1..n_candidates ({}), found {}",
                    self.n_candidates, self.n_elite
                ))
            }
            _ => {}
        }
        if self.pose_scale.iter().any(|s| !s.is_finite() || *s == 0.0)
            || self.pose_offset.iter().any(|s| !s.is_finite())
        {
            return Err("pose_offset/pose_scale must be finite, scale non-zero".into());
        }
        if self.default_guidance == 0 || self.default_guidance > self.n_candidates {
            return Err("default_guidance must be in 1..=n_candidates".into());
        }
        if self.default_iterations == 0 || self.default_iterations > self.max_iterations {
            return Err("default_iterations must be in 1..=max_iterations".into());
        }
        Ok(())
    }

    /// The steps the content version covers: format 3's, none in format 2.
    pub fn version_steps(&self) -> Option<[f64; 2]> {
        (self.format_version == STEPPED_FORMAT_VERSION)
            .then_some([self.elite_step, self.offspring_step])
    }

    /// Whether the steps differ from format 2's loop (0, 1).
    pub fn stepped(&self) -> bool {
        (self.elite_step, self.offspring_step) != (0.0, 1.0)
    }

    /// The steps are fractions, only format 3 may move them, and only the elitist loop has them.
    fn check_steps(&self) -> Result<(), String> {
        for (name, v) in [
            ("elite_step", self.elite_step),
            ("offspring_step", self.offspring_step),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("{name} is {v}, must be in [0, 1]"));
            }
        }
        match (self.format_version, self.stepped()) {
            (v, true) if v != STEPPED_FORMAT_VERSION => {
                Err("elite_step/offspring_step other than (0, 1) need format_version 3".into())
            }
            (STEPPED_FORMAT_VERSION, false) => {
                Err("format_version 3 with the format-2 steps (0, 1); write 2".into())
            }
            _ if self.stepped() && self.loop_kind == Loop::Paper => {
                Err("the paper loop has no steps (elite_step 0, offspring_step 1)".into())
            }
            _ => Ok(()),
        }
    }

    /// `d_h = d / h`.
    pub fn d_head(&self) -> usize {
        self.d_model / self.n_heads
    }
}
