//! The model folder's `manifest.json` (models/README.md §8).

use serde::Deserialize;
use std::collections::BTreeMap;

/// The only format this engine reads.
pub const FORMAT: &str = "evadrive-model";
/// The format versions this engine reads: 3 adds the elitist loop's steps (models/README.md §6
/// step 2); a format-2 manifest has none and runs with (`elite_step`, `offspring_step`) = (0, 1);
/// 4 adds the gather critic (§5b) and always holds the steps ((0, 1) allowed).
pub const FORMAT_VERSIONS: [u64; 3] = [2, STEPPED_FORMAT_VERSION, GATHER_FORMAT_VERSION];
/// The version whose manifests carry the steps.
pub const STEPPED_FORMAT_VERSION: u64 = 3;
/// The version whose manifests declare the gather critic (models/README.md §5b).
pub const GATHER_FORMAT_VERSION: u64 = 4;
/// The critic kinds a format-4 manifest may declare.
pub const CRITIC_KINDS: [&str; 1] = ["gather"];
/// The most points a gather critic may read around each pose.
pub const MAX_GATHER_POINTS: usize = 64;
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
    /// Format 4's `critic` declaration as written (checked by [`Manifest::check`]).
    #[serde(default, rename = "critic")]
    pub critic_json: Option<serde_json::Value>,
    /// The gather critic (models/README.md §5b) a format-4 manifest declares, parsed from
    /// `critic` by [`Manifest::check`]; `None`: the pooled critic of §5 alone.
    #[serde(skip)]
    pub gather: Option<Gather>,
}

/// The gather critic's declaration (models/README.md §5b): the raster the image tokens carry
/// and the points read around each candidate pose.
#[derive(Debug, Clone, PartialEq)]
pub struct Gather {
    /// `C`.
    pub channels: usize,
    /// `H`.
    pub rows: usize,
    /// `W`.
    pub cols: usize,
    /// `[ph, pw]`: each token holds one `ph x pw` patch of every channel.
    pub patch: [usize; 2],
    /// `f0`: the first image feature of the raster.
    pub feature_offset: usize,
    /// `[x0, y0]`, metres: the corner of cell (0, 0).
    pub origin: [f64; 2],
    /// `c`, metres: the side of a cell.
    pub cell: f64,
    /// `[u_q, v_q]`, metres: along the heading and to its left.
    pub points: Vec<[f64; 2]>,
    /// The declaration as canonical JSON (sorted keys, no spaces, Python's number spelling),
    /// which the content version covers.
    pub canonical: String,
}

impl Gather {
    /// `Q`.
    pub fn q(&self) -> usize {
        self.points.len()
    }

    /// `Q C`, the width of one pose's reads.
    pub fn width(&self) -> usize {
        self.points.len() * self.channels
    }

    /// Parses and checks a `critic` declaration against the model's `L` and `D_f` (Python's
    /// `config.check_gather`, message for message).
    pub fn parse(c: &serde_json::Value, n_tokens: usize, d_image: usize) -> Result<Gather, String> {
        use serde_json::Value;
        let kind = c.get("kind").and_then(Value::as_str);
        let Some(obj) = c
            .as_object()
            .filter(|_| kind.is_some_and(|k| CRITIC_KINDS.contains(&k)))
        else {
            return Err(format!("critic.kind must be one of {CRITIC_KINDS:?}"));
        };
        if sorted_keys(obj) != ["kind", "points", "raster"] {
            return Err("critic must have exactly kind, raster and points".into());
        }
        let raster_keys = [
            "cell",
            "channels",
            "cols",
            "feature_offset",
            "origin",
            "patch",
            "rows",
        ];
        fn sorted_keys(o: &serde_json::Map<String, serde_json::Value>) -> Vec<&str> {
            let mut k: Vec<&str> = o.keys().map(String::as_str).collect();
            k.sort_unstable();
            k
        }
        let Some(r) = c["raster"]
            .as_object()
            .filter(|r| sorted_keys(r) == raster_keys)
        else {
            return Err(format!("critic.raster must have exactly {raster_keys:?}"));
        };
        // channels, rows, cols and the patch at least 1, feature_offset at least 0.
        let int = |v: &Value| v.as_u64().and_then(|v| usize::try_from(v).ok());
        let positive = |v: &Value| int(v).filter(|&v| v >= 1);
        let patch = match r["patch"].as_array().map(Vec::as_slice) {
            Some([a, b]) => positive(a).zip(positive(b)),
            _ => None,
        };
        let (Some(channels), Some(rows), Some(cols), Some(feature_offset), Some((ph, pw))) = (
            positive(&r["channels"]),
            positive(&r["rows"]),
            positive(&r["cols"]),
            int(&r["feature_offset"]),
            patch,
        ) else {
            return Err(
                "critic.raster channels, rows, cols, patch must be positive integers".into(),
            );
        };
        if rows % ph != 0 || cols % pw != 0 || (rows / ph).checked_mul(cols / pw) != Some(n_tokens)
        {
            return Err(format!(
                "critic.raster: (rows / patch[0]) x (cols / patch[1]) patches must tile the \
                 {n_tokens} image tokens"
            ));
        }
        let cells = channels
            .checked_mul(ph)
            .and_then(|v| v.checked_mul(pw))
            .and_then(|v| v.checked_add(feature_offset));
        if cells.is_none_or(|v| v > d_image) {
            return Err(format!(
                "critic.raster: feature_offset + channels x patch cells exceeds d_image {d_image}"
            ));
        }
        let finite = |v: &Value| v.as_f64().filter(|v| v.is_finite());
        let pair = |v: &Value| -> Option<[f64; 2]> {
            match v.as_array()?.as_slice() {
                [a, b] => Some([finite(a)?, finite(b)?]),
                _ => None,
            }
        };
        let (Some(origin), Some(cell)) =
            (pair(&r["origin"]), finite(&r["cell"]).filter(|c| *c > 0.0))
        else {
            return Err(
                "critic.raster: origin must be two finite numbers and cell positive".into(),
            );
        };
        let points: Option<Vec<[f64; 2]>> = c["points"]
            .as_array()
            .filter(|p| (1..=MAX_GATHER_POINTS).contains(&p.len()))
            .and_then(|p| p.iter().map(pair).collect());
        let Some(points) = points else {
            return Err(format!(
                "critic.points must be 1 to {MAX_GATHER_POINTS} pairs of finite numbers"
            ));
        };
        Ok(Gather {
            channels,
            rows,
            cols,
            patch: [ph, pw],
            feature_offset,
            origin,
            cell,
            points,
            canonical: canonical_json(c),
        })
    }
}

/// `json.dumps(v, sort_keys=True, separators=(",", ":"))` as Python writes it: keys sorted,
/// no spaces, integers as integers and floats in Python's `repr` (shortest round trip; `1e+16`,
/// `1e-05`, `4.0`).
pub fn canonical_json(v: &serde_json::Value) -> String {
    use serde_json::Value;
    match v {
        Value::Null => "null".into(),
        Value::Bool(b) => b.to_string(),
        Value::Number(n) => match (n.as_u64(), n.as_i64(), n.as_f64()) {
            (Some(u), _, _) => u.to_string(),
            (None, Some(i), _) => i.to_string(),
            (None, None, Some(f)) => python_float(f),
            _ => n.to_string(),
        },
        Value::String(s) => Value::String(s.clone()).to_string(),
        Value::Array(a) => {
            let items: Vec<String> = a.iter().map(canonical_json).collect();
            format!("[{}]", items.join(","))
        }
        Value::Object(o) => {
            let mut keys: Vec<&String> = o.keys().collect();
            keys.sort_unstable();
            let items: Vec<String> = keys
                .into_iter()
                .map(|k| format!("{}:{}", Value::String(k.clone()), canonical_json(&o[k])))
                .collect();
            format!("{{{}}}", items.join(","))
        }
    }
}

/// Python's `repr(float)`: the shortest digits that round-trip, fixed notation for decimal
/// exponents -4..16, else `d.ddde+XX`.
fn python_float(f: f64) -> String {
    if f.is_nan() {
        return "NaN".into();
    }
    if f.is_infinite() {
        return if f > 0.0 { "Infinity" } else { "-Infinity" }.into();
    }
    // `{:e}` writes the shortest round-trip digits: `-1.2345e-7`, `4e0`.
    let e = format!("{f:e}");
    let (mantissa, exp) = e.split_once('e').expect("exponent");
    let exp: i32 = exp.parse().expect("integer exponent");
    let (sign, mantissa) = match mantissa.strip_prefix('-') {
        Some(m) => ("-", m),
        None => ("", mantissa),
    };
    let digits: String = mantissa.chars().filter(|c| *c != '.').collect();
    if (-4..16).contains(&exp) {
        let n = digits.len() as i32;
        let body = if exp < 0 {
            format!("0.{}{digits}", "0".repeat((-exp - 1) as usize))
        } else if exp + 1 >= n {
            format!("{digits}{}.0", "0".repeat((exp + 1 - n) as usize))
        } else {
            let (a, b) = digits.split_at((exp + 1) as usize);
            format!("{a}.{b}")
        };
        format!("{sign}{body}")
    } else {
        let m = if digits.len() > 1 {
            format!("{}.{}", &digits[..1], &digits[1..])
        } else {
            digits
        };
        let es = if exp < 0 { "-" } else { "+" };
        format!("{sign}{m}e{es}{:02}", exp.abs())
    }
}

fn one() -> f64 {
    1.0
}

/// Longest accepted explicit `version`.
pub const MAX_VERSION_LEN: usize = 128;

/// `sha256-` and the first 16 hex digits of SHA-256 over `actor.safetensors` then
/// `critic.safetensors`, then, for a format-3 or 4 manifest, its `elite_step` and
/// `offspring_step` as little-endian float64, then for a format-4 manifest its `critic` as
/// canonical JSON ([`canonical_json`]) (models/README.md §8, Python's `export.content_version`):
/// equal weights and loop, equal version, whatever the folder is called.
pub fn content_version(
    actor: &[u8],
    critic: &[u8],
    steps: Option<[f64; 2]>,
    critic_declaration: Option<&str>,
) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new().chain_update(actor).chain_update(critic);
    for v in steps.into_iter().flatten() {
        h.update(v.to_le_bytes());
    }
    if let Some(c) = critic_declaration {
        h.update(c.as_bytes());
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
        self.check_critic()?;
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

    /// The steps the content version covers: format 3's and 4's, none in format 2.
    pub fn version_steps(&self) -> Option<[f64; 2]> {
        matches!(
            self.format_version,
            STEPPED_FORMAT_VERSION | GATHER_FORMAT_VERSION
        )
        .then_some([self.elite_step, self.offspring_step])
    }

    /// The critic declaration the content version covers: format 4's, canonical JSON.
    pub fn version_critic(&self) -> Option<&str> {
        self.gather.as_ref().map(|g| g.canonical.as_str())
    }

    /// Format 4 declares the gather critic (parsed into `gather`); formats 2 and 3 have none.
    fn check_critic(&self) -> Result<(), String> {
        match (&self.critic_json, self.format_version) {
            (None, GATHER_FORMAT_VERSION) => Err("missing field critic (format_version 4)".into()),
            (Some(_), v) if v != GATHER_FORMAT_VERSION => {
                Err("unknown field critic (only format_version 4 declares one)".into())
            }
            _ => Ok(()),
        }
    }

    /// Whether the steps differ from format 2's loop (0, 1).
    pub fn stepped(&self) -> bool {
        (self.elite_step, self.offspring_step) != (0.0, 1.0)
    }

    /// The steps are fractions, only formats 3 and 4 may move them, and only the elitist loop has them.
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
            (v, true) if v != STEPPED_FORMAT_VERSION && v != GATHER_FORMAT_VERSION => {
                Err("elite_step/offspring_step other than (0, 1) need format_version 3 or 4".into())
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
