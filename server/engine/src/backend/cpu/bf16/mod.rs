//! bfloat16 layer products (the CPU backend's `bf16` precision, issue 15).
//!
//! A layer's weights are rounded to bfloat16 once at load and packed for the products; each
//! product rounds its activations to bfloat16 (round to nearest even), multiplies on the
//! processor's matrix units and accumulates in float32. Biases, residual sums, softmax, layer
//! norm, the critic's sigmoid and the Pareto step stay float32 or wider (they never come here).
//! The gather critic's branch (format 4, models/README.md §5b: its reads, per-pose products and
//! layers) also stays float32 in this mode: its layers are built outside the bf16 packing.
//!
//! Kernels, chosen at run time ([`select`]):
//! - [`Isa::Amx`]: AMX-BF16 tiles, `tdpbf16ps` on 32 x 32 output blocks (four accumulator tiles),
//!   written as `asm!` (the AMX intrinsics are unstable in Rust). Linux hands out the tile state
//!   only on request: `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)` once per process.
//! - [`Isa::Avx512Bf16`]: `vdpbf16ps` (`_mm512_dpbf16_ps`), 8 x 32 output blocks.
//! - [`Isa::Emulated`]: the same bfloat16 inputs and the same order of float32 additions as
//!   `vdpbf16ps` on plain float32 arithmetic (a product of two bfloat16 values is exact in
//!   float32, so `acc + a * b` rounds once, as the instruction does; the instruction also treats
//!   denormals as zero, the emulation does not). Never chosen by itself
//!   (slower than float32): it gives bfloat16 numerics on any machine, for tests and accuracy runs.
//! - [`Isa::F32`]: no bfloat16 unit; the layer products stay on the float32 path (faer), so
//!   the mode is exactly the float32 mode.
//!
//! Every output element is one dot product over the padded inner dimension in a fixed order
//! (pairs in order, tiles of 32 in order), whatever the number of rows or the row's position:
//! results are deterministic and batch-invariant within a kernel. Kernels may differ from one
//! another in the last bits (AMX's internal accumulation is not specified to the bit).

use std::sync::OnceLock;

/// Which kernel runs the bfloat16 layer products.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Isa {
    Amx,
    Avx512Bf16,
    Emulated,
    F32,
}

impl Isa {
    pub fn label(self) -> &'static str {
        match self {
            Isa::Amx => "amx-bf16",
            Isa::Avx512Bf16 => "avx512-bf16",
            Isa::Emulated => "bf16-emulated",
            Isa::F32 => "f32-fallback",
        }
    }

    /// Parses `EVADRIVE_CPU_ISA`'s values.
    pub fn parse(s: &str) -> Option<Isa> {
        match s.trim().to_ascii_lowercase().as_str() {
            "amx" | "amx-bf16" => Some(Isa::Amx),
            "avx512bf16" | "avx512-bf16" | "avx512_bf16" => Some(Isa::Avx512Bf16),
            "emulated" | "bf16-emulated" => Some(Isa::Emulated),
            "f32" | "none" => Some(Isa::F32),
            _ => None,
        }
    }

    /// Whether this machine can run the kernel (AMX: the tile state was granted).
    pub fn available(self) -> bool {
        match self {
            Isa::Amx => caps().amx,
            Isa::Avx512Bf16 => caps().avx512bf16,
            Isa::Emulated | Isa::F32 => true,
        }
    }

    /// This kernel where the machine has it, else the next one down
    /// (AMX, AVX512-BF16, float32; the emulation is always there).
    pub fn or_fallback(self) -> Isa {
        let order = [Isa::Amx, Isa::Avx512Bf16, Isa::F32];
        match self {
            Isa::Emulated | Isa::F32 => self,
            _ => order
                .iter()
                .copied()
                .skip_while(|&i| i != self)
                .find(|i| i.available())
                .unwrap_or(Isa::F32),
        }
    }
}

/// What the processor (and the OS) offers.
#[derive(Debug, Clone, Copy)]
pub struct Caps {
    pub amx: bool,
    pub avx512bf16: bool,
    /// Why AMX is not used, where it is not.
    pub amx_note: &'static str,
}

pub fn caps() -> Caps {
    static CAPS: OnceLock<Caps> = OnceLock::new();
    *CAPS.get_or_init(detect)
}

#[cfg(target_arch = "x86_64")]
fn detect() -> Caps {
    use std::arch::x86_64::__cpuid_count;
    let avx512bf16 = std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512bf16");
    // CPUID.(7, 0):EDX bit 22 AMX-BF16, bit 24 AMX-TILE.
    let leaf7 = __cpuid_count(7, 0);
    let cpu_amx = leaf7.edx & (1 << 22) != 0 && leaf7.edx & (1 << 24) != 0;
    let (amx, amx_note) = if !cpu_amx {
        (false, "the CPU has no AMX-BF16")
    } else if !request_tile_state() {
        (false, "the OS refused the AMX tile state (arch_prctl)")
    } else if !checked(Isa::Amx) {
        (false, "the AMX kernel failed its start-up self-check")
    } else {
        (true, "")
    };
    let avx512bf16 = avx512bf16 && checked(Isa::Avx512Bf16);
    Caps {
        amx,
        avx512bf16,
        amx_note,
    }
}

/// [`self_check`], where a kernel that panics (a bug, not a wrong answer) fails its check too:
/// the process falls back instead of dying at start-up.
#[cfg(target_arch = "x86_64")]
fn checked(isa: Isa) -> bool {
    std::panic::catch_unwind(|| self_check(isa)).unwrap_or(false)
}

/// A hardware kernel is enabled only after it reproduces the portable emulation on a product
/// with ragged edges (m, k, n not multiples of any block) within float32 accumulation error:
/// a kernel that has not run on this CPU model before must not answer wrongly, it falls back
/// (and says so in the backend label) instead. Runs once per process, before `caps()` exists,
/// so it calls the kernels directly.
#[cfg(target_arch = "x86_64")]
fn self_check(isa: Isa) -> bool {
    let (m, k, n) = (37, 83, 45);
    let fill = |len: usize, salt: u32| -> Vec<f32> {
        (0..len as u32)
            .map(|i| ((i.wrapping_mul(2_654_435_761) ^ salt) % 2001) as f32 / 1000.0 - 1.0)
            .collect()
    };
    let (x, w) = (fill(m * k, 0x5bd1), fill(n * k, 0x1b87));
    let emu = PackedB::from_weight(&w, k, n, Isa::Emulated).expect("bf16 packing");
    let hw = PackedB::from_weight(&w, k, n, isa).expect("bf16 packing");
    let mut want = vec![0.0f32; m * n];
    emulated_gemm(&mut want, n, &pack_a(&x, m, k, k, m, emu.kp), m, &emu);
    let mut got = vec![0.0f32; m * n];
    match isa {
        Isa::Amx => {
            let mp = round_up(m, AMX_MR);
            // SAFETY: AMX-BF16/TILE were detected and the tile state granted just before.
            unsafe { amx::gemm(&mut got, n, &pack_a(&x, m, k, k, mp, hw.kp), m, mp, &hw) }
        }
        Isa::Avx512Bf16 => {
            // SAFETY: AVX512F and AVX512-BF16 were detected just before.
            let a = unsafe { avx512::pack_a(&x, m, k, k, m, hw.kp) };
            if a != pack_a(&x, m, k, k, m, hw.kp) {
                return false; // the vectorised rounding must be the scalar one, bit for bit
            }
            // SAFETY: as above.
            unsafe { avx512::gemm(&mut got, n, &a, m, &hw) }
        }
        _ => return true,
    }
    // |x|, |w| <= 1: each output sums k products of magnitude <= 1, so float32 accumulation in
    // another order differs by at most about k^2 u; 1e-3 is far above that and far below a bug.
    got.iter().zip(&want).all(|(g, e)| (g - e).abs() <= 1e-3)
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> Caps {
    Caps {
        amx: false,
        avx512bf16: false,
        amx_note: "not x86_64",
    }
}

/// `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`: Linux enables the AMX tile data
/// state for a process only after this; without it the first tile instruction faults.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn request_tile_state() -> bool {
    const SYS_ARCH_PRCTL: isize = 158;
    const ARCH_REQ_XCOMP_PERM: usize = 0x1023;
    const XFEATURE_XTILEDATA: usize = 18;
    let ret: isize;
    // SAFETY: the arch_prctl system call; it reads and writes no user memory for this request.
    unsafe {
        std::arch::asm!(
            "syscall",
            inlateout("rax") SYS_ARCH_PRCTL => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack)
        );
    }
    ret == 0
}

#[cfg(all(target_arch = "x86_64", not(target_os = "linux")))]
fn request_tile_state() -> bool {
    false
}

/// The kernel for the bf16 mode: `EVADRIVE_CPU_ISA` (`amx`, `avx512bf16`, `emulated`, `f32`)
/// forces one (falling back where the machine lacks it), else the best the machine has.
pub fn select() -> Isa {
    match std::env::var("EVADRIVE_CPU_ISA") {
        Ok(v) if !v.is_empty() => match Isa::parse(&v) {
            Some(isa) => isa.or_fallback(),
            None => panic!("EVADRIVE_CPU_ISA={v}: expected amx, avx512bf16, emulated or f32"),
        },
        _ => Isa::Amx.or_fallback(),
    }
}

/// `x` rounded to bfloat16 (to nearest, ties to even; NaN stays NaN).
#[inline(always)]
pub fn to_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) | 0x40) as u16;
    }
    let round = 0x7fff + ((b >> 16) & 1);
    (b.wrapping_add(round) >> 16) as u16
}

#[inline(always)]
pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// Inner dimension padding (an AMX tile row: 32 bfloat16) and output column padding
/// (two 16-column panels, the width of every kernel's block).
const KPAD: usize = 32;
const NPAD: usize = 32;
/// Output rows per AMX block (two 16-row tiles).
const AMX_MR: usize = 32;
/// Output rows per AVX512-BF16 block.
const AVX_MR: usize = 8;

fn round_up(x: usize, m: usize) -> usize {
    x.div_ceil(m) * m
}

/// `B [k, n]` (the layer's `W^T`) in bfloat16, in 16-column panels of column pairs: panel `p`,
/// pair `q` (rows `2q, 2q + 1`), column `c` is at `p * kp * 16 + q * 32 + 2c + (0 | 1)`; the
/// layout AMX's B tiles and `vdpbf16ps` read. Zero-padded to `kp x np`.
#[derive(Debug, Clone)]
pub struct PackedB {
    data: Vec<u16>,
    pub k: usize,
    pub n: usize,
    kp: usize,
    np: usize,
    pub isa: Isa,
}

impl PackedB {
    /// From `W [n, k]` row-major (PyTorch's Linear layout); `None` for [`Isa::F32`].
    pub fn from_weight(w: &[f32], k: usize, n: usize, isa: Isa) -> Option<PackedB> {
        if isa == Isa::F32 {
            return None;
        }
        assert_eq!(w.len(), k * n);
        let (kp, np) = (round_up(k, KPAD), round_up(n, NPAD));
        let mut data = vec![0u16; kp * np];
        for j in 0..n {
            let (p, c) = (j / 16, j % 16);
            for kk in 0..k {
                data[p * kp * 16 + (kk / 2) * 32 + 2 * c + (kk % 2)] = to_bf16(w[j * k + kk]);
            }
        }
        Some(PackedB {
            data,
            k,
            n,
            kp,
            np,
            isa,
        })
    }

    fn panel_stride(&self) -> usize {
        self.kp * 16
    }
}

/// `x [m, k]` (row stride `rs`) in bfloat16, row stride `kp`, zero-padded to `mp` rows.
fn pack_a(x: &[f32], m: usize, k: usize, rs: usize, mp: usize, kp: usize) -> Vec<u16> {
    let mut a = vec![0u16; mp * kp];
    for i in 0..m {
        for (d, &s) in a[i * kp..i * kp + k].iter_mut().zip(&x[i * rs..i * rs + k]) {
            *d = to_bf16(s);
        }
    }
    a
}

/// [`pack_a`] for the hardware kernels: vectorised where the CPU converts to bfloat16 itself
/// (every AMX-BF16 CPU has AVX512-BF16 too), else [`pack_a`].
#[cfg(target_arch = "x86_64")]
fn pack_a_hw(x: &[f32], m: usize, k: usize, rs: usize, mp: usize, kp: usize) -> Vec<u16> {
    if caps().avx512bf16 {
        // SAFETY: AVX512F and AVX512-BF16 were detected (and self-checked).
        unsafe { avx512::pack_a(x, m, k, rs, mp, kp) }
    } else {
        pack_a(x, m, k, rs, mp, kp)
    }
}

/// `dst [m, n] (row stride ds) += x [m, k] (row stride rs) B`.
pub fn gemm(dst: &mut [f32], ds: usize, x: &[f32], m: usize, rs: usize, b: &PackedB) {
    let (k, n) = (b.k, b.n);
    if m == 0 || n == 0 {
        return;
    }
    assert!((m - 1) * rs + k <= x.len(), "x out of bounds");
    assert!((m - 1) * ds + n <= dst.len(), "dst out of bounds");
    match b.isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Amx => {
            assert!(caps().amx, "AMX kernel on a machine without AMX");
            let mp = round_up(m, AMX_MR);
            let a = pack_a_hw(x, m, k, rs, mp, b.kp);
            // SAFETY: AMX was detected and the tile state granted; the buffers are padded to
            // the blocks the kernel reads.
            unsafe { amx::gemm(dst, ds, &a, m, mp, b) }
        }
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512Bf16 => {
            assert!(caps().avx512bf16, "AVX512-BF16 kernel without AVX512-BF16");
            let a = pack_a_hw(x, m, k, rs, m, b.kp);
            // SAFETY: the features were detected; the buffers are padded as the kernel reads.
            unsafe { avx512::gemm(dst, ds, &a, m, b) }
        }
        Isa::Emulated => {
            let a = pack_a(x, m, k, rs, m, b.kp);
            emulated_gemm(dst, ds, &a, m, b)
        }
        _ => unreachable!("no bf16 kernel for {:?}", b.isa),
    }
}

/// Adds a block's accumulators `acc [rows][16]` of panel `p` to `dst`, columns `< n` only.
#[inline(always)]
fn add_block(dst: &mut [f32], ds: usize, i0: usize, rows: usize, j0: usize, n: usize, acc: &[f32]) {
    let cols = n.saturating_sub(j0).min(16);
    if cols == 0 {
        return; // a padding panel past the last column (n <= 16 mod 32)
    }
    for r in 0..rows {
        let d = &mut dst[(i0 + r) * ds + j0..(i0 + r) * ds + j0 + cols];
        for (v, &a) in d.iter_mut().zip(&acc[r * 16..r * 16 + cols]) {
            *v += a;
        }
    }
}

/// Portable kernel with `vdpbf16ps`'s arithmetic: per pair, the odd product is added first,
/// then the even one, each add rounded once in float32.
fn emulated_gemm(dst: &mut [f32], ds: usize, a: &[u16], m: usize, b: &PackedB) {
    let (kp, ps) = (b.kp, b.panel_stride());
    let mut acc = [0f32; 16];
    let mut bf = vec![0f32; ps];
    for p in 0..b.np / 16 {
        if p * 16 >= b.n {
            break;
        }
        for (d, &s) in bf.iter_mut().zip(&b.data[p * ps..(p + 1) * ps]) {
            *d = from_bf16(s);
        }
        for i in 0..m {
            acc.fill(0.0);
            let ar = &a[i * kp..(i + 1) * kp];
            for (q, bq) in bf.chunks_exact(32).enumerate() {
                let (a0, a1) = (from_bf16(ar[2 * q]), from_bf16(ar[2 * q + 1]));
                for c in 0..16 {
                    acc[c] += a1 * bq[2 * c + 1];
                    acc[c] += a0 * bq[2 * c];
                }
            }
            add_block(dst, ds, i, 1, p * 16, b.n, &acc);
        }
    }
}

// The AVX-512 intrinsics are stable since Rust 1.89, above the workspace's declared 1.85; the
// crate already needs 1.89 for `target_feature(enable = "avx512f")` (simd.rs), and the container
// builds with 1.95.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::incompatible_msrv)]
mod avx512;

#[cfg(target_arch = "x86_64")]
mod amx;

#[cfg(test)]
mod tests;
