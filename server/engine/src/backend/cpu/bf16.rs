//! bfloat16 layer products (the CPU backend's `bf16` precision, issue 15).
//!
//! A layer's weights are rounded to bfloat16 once at load and packed for the products; each
//! product rounds its activations to bfloat16 (round to nearest even), multiplies on the
//! processor's matrix units and accumulates in float32. Biases, residual sums, softmax, layer
//! norm, the critic's sigmoid and the Pareto step stay float32 or wider (they never come here).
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
    } else {
        (true, "")
    };
    Caps {
        amx,
        avx512bf16,
        amx_note,
    }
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
            let a = pack_a(x, m, k, rs, mp, b.kp);
            // SAFETY: AMX was detected and the tile state granted; the buffers are padded to
            // the blocks the kernel reads.
            unsafe { amx::gemm(dst, ds, &a, m, mp, b) }
        }
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512Bf16 => {
            assert!(caps().avx512bf16, "AVX512-BF16 kernel without AVX512-BF16");
            let a = pack_a(x, m, k, rs, m, b.kp);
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
mod avx512 {
    use super::{add_block, PackedB, AVX_MR};
    use std::arch::x86_64::*;

    /// `MR` rows by two panels (32 columns) of `dst += A B` over the whole padded inner dimension.
    #[inline(always)]
    unsafe fn block<const MR: usize>(
        a: *const u16,
        kp: usize,
        b0: *const u16,
        b1: *const u16,
        acc: &mut [[__m512; 2]; MR],
    ) {
        for q in 0..kp / 2 {
            let v0 = _mm512_loadu_si512(b0.add(q * 32) as *const __m512i);
            let v1 = _mm512_loadu_si512(b1.add(q * 32) as *const __m512i);
            let (v0, v1) = (
                std::mem::transmute::<__m512i, __m512bh>(v0),
                std::mem::transmute::<__m512i, __m512bh>(v1),
            );
            for (r, row) in acc.iter_mut().enumerate() {
                let pair = (a.add(r * kp + 2 * q) as *const i32).read_unaligned();
                let av = std::mem::transmute::<__m512i, __m512bh>(_mm512_set1_epi32(pair));
                row[0] = _mm512_dpbf16_ps(row[0], av, v0);
                row[1] = _mm512_dpbf16_ps(row[1], av, v1);
            }
        }
    }

    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn rows<const MR: usize>(
        dst: &mut [f32],
        ds: usize,
        a: &[u16],
        i0: usize,
        b: &PackedB,
        p: usize,
    ) {
        let (kp, ps) = (b.kp, b.panel_stride());
        let mut acc = [[_mm512_setzero_ps(); 2]; MR];
        let bp = b.data.as_ptr().add(p * ps);
        block::<MR>(a.as_ptr().add(i0 * kp), kp, bp, bp.add(ps), &mut acc);
        let mut out = [0f32; 16 * AVX_MR];
        for half in 0..2 {
            for (r, row) in acc.iter().enumerate() {
                _mm512_storeu_ps(out.as_mut_ptr().add(r * 16), row[half]);
            }
            add_block(dst, ds, i0, MR, (p + half) * 16, b.n, &out);
        }
    }

    /// # Safety
    /// AVX512F and AVX512-BF16 must be present; `a` is `[m, kp]` bfloat16.
    pub unsafe fn gemm(dst: &mut [f32], ds: usize, a: &[u16], m: usize, b: &PackedB) {
        assert!(a.len() >= m * b.kp);
        for p in (0..b.np / 16).step_by(2) {
            if p * 16 >= b.n {
                break;
            }
            let mut i0 = 0;
            while i0 + AVX_MR <= m {
                rows::<AVX_MR>(dst, ds, a, i0, b, p);
                i0 += AVX_MR;
            }
            match m - i0 {
                0 => {}
                1 => rows::<1>(dst, ds, a, i0, b, p),
                2 => rows::<2>(dst, ds, a, i0, b, p),
                3 => rows::<3>(dst, ds, a, i0, b, p),
                4 => rows::<4>(dst, ds, a, i0, b, p),
                5 => rows::<5>(dst, ds, a, i0, b, p),
                6 => rows::<6>(dst, ds, a, i0, b, p),
                _ => rows::<7>(dst, ds, a, i0, b, p),
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod amx {
    use super::{add_block, PackedB, AMX_MR};
    use std::arch::asm;

    /// Palette 1; tiles 0-3 the float32 accumulators (16 x 16), 4-5 A (16 rows x 32 bf16),
    /// 6-7 B (16 pair rows x 16 column pairs): every tile 16 rows of 64 bytes.
    #[repr(C, align(64))]
    struct TileConfig([u8; 64]);

    fn config() -> TileConfig {
        let mut c = [0u8; 64];
        c[0] = 1;
        for t in 0..8 {
            c[16 + 2 * t..18 + 2 * t].copy_from_slice(&64u16.to_le_bytes());
            c[48 + t] = 16;
        }
        TileConfig(c)
    }

    /// # Safety
    /// AMX must be present and its tile state granted; `a` is `[mp, kp]` bfloat16 with `mp`
    /// a multiple of 32.
    pub unsafe fn gemm(dst: &mut [f32], ds: usize, a: &[u16], m: usize, mp: usize, b: &PackedB) {
        let (kp, ps) = (b.kp, b.panel_stride());
        assert!(mp % AMX_MR == 0 && a.len() >= mp * kp);
        let cfg = config();
        let mut c = [[0f32; 256]; 4];
        let a_stride = kp * 2;
        let (b_stride, c_stride) = (64usize, 64usize);
        asm!("ldtilecfg [{0}]", in(reg) cfg.0.as_ptr(), options(nostack, readonly));
        for p in (0..b.np / 16).step_by(2) {
            if p * 16 >= b.n {
                break;
            }
            let b0 = b.data.as_ptr().add(p * ps);
            let b1 = b0.add(ps);
            for i0 in (0..mp).step_by(AMX_MR) {
                if i0 >= m {
                    break;
                }
                asm!(
                    "tilezero tmm0",
                    "tilezero tmm1",
                    "tilezero tmm2",
                    "tilezero tmm3",
                    options(nostack, nomem)
                );
                let a0 = a.as_ptr().add(i0 * kp);
                let a1 = a0.add(16 * kp);
                for kt in 0..kp / 32 {
                    asm!(
                        "tileloadd tmm4, [{a0} + {sa}*1]",
                        "tileloadd tmm5, [{a1} + {sa}*1]",
                        "tileloadd tmm6, [{b0} + {sb}*1]",
                        "tileloadd tmm7, [{b1} + {sb}*1]",
                        "tdpbf16ps tmm0, tmm4, tmm6",
                        "tdpbf16ps tmm1, tmm4, tmm7",
                        "tdpbf16ps tmm2, tmm5, tmm6",
                        "tdpbf16ps tmm3, tmm5, tmm7",
                        a0 = in(reg) a0.add(kt * 32),
                        a1 = in(reg) a1.add(kt * 32),
                        b0 = in(reg) b0.add(kt * 16 * 32),
                        b1 = in(reg) b1.add(kt * 16 * 32),
                        sa = in(reg) a_stride,
                        sb = in(reg) b_stride,
                        options(nostack, readonly)
                    );
                }
                asm!(
                    "tilestored [{c0} + {s}*1], tmm0",
                    "tilestored [{c1} + {s}*1], tmm1",
                    "tilestored [{c2} + {s}*1], tmm2",
                    "tilestored [{c3} + {s}*1], tmm3",
                    c0 = in(reg) c[0].as_mut_ptr(),
                    c1 = in(reg) c[1].as_mut_ptr(),
                    c2 = in(reg) c[2].as_mut_ptr(),
                    c3 = in(reg) c[3].as_mut_ptr(),
                    s = in(reg) c_stride,
                    options(nostack)
                );
                for (t, acc) in c.iter().enumerate() {
                    let (ri, half) = (t / 2, t % 2);
                    let r0 = i0 + 16 * ri;
                    if r0 < m {
                        add_block(dst, ds, r0, (m - r0).min(16), (p + half) * 16, b.n, acc);
                    }
                }
            }
        }
        asm!("tilerelease", options(nostack, nomem));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding() {
        assert_eq!(to_bf16(1.0), 0x3f80);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties to even (1).
        assert_eq!(to_bf16(1.0 + 1.0 / 256.0), 0x3f80);
        assert_eq!(to_bf16(1.0 + 3.0 / 256.0), 0x3f82);
        assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
        assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
        assert_eq!(from_bf16(to_bf16(-2.5)), -2.5);
    }

    #[test]
    fn fallback_order() {
        assert_eq!(Isa::F32.or_fallback(), Isa::F32);
        assert_eq!(Isa::Emulated.or_fallback(), Isa::Emulated);
        let amx = Isa::Amx.or_fallback();
        assert!(amx.available());
        let avx = Isa::Avx512Bf16.or_fallback();
        assert!(avx == Isa::Avx512Bf16 || avx == Isa::F32);
        assert_eq!(avx == Isa::Avx512Bf16, caps().avx512bf16);
    }

    fn kernels() -> Vec<Isa> {
        let mut v = vec![Isa::Emulated];
        for isa in [Isa::Amx, Isa::Avx512Bf16] {
            if isa.available() {
                v.push(isa);
            } else {
                eprintln!(
                    "*** SKIPPED the {} kernel: {} ***",
                    isa.label(),
                    if isa == Isa::Amx {
                        caps().amx_note
                    } else {
                        "the CPU has no AVX512-BF16"
                    }
                );
            }
        }
        v
    }

    fn values(n: usize, salt: u64) -> Vec<f32> {
        let mut s = salt.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
            })
            .collect()
    }

    /// The head's layer shapes (paper: 128 query rows per block, d = 256, F = 1024, fused
    /// `[k; v]` and `[q; k; v]`, the critic's 16 rows) and odd ones, against float64.
    ///
    /// Tolerances, with `S = sum_k |a_k b_k|` over float32 inputs and `u = 2^-24`:
    /// against float64 on the bfloat16-rounded inputs, `(k_pad + 2) u (S + |c0|)` (float32
    /// accumulation only); against float64 on the float32 inputs, `2^-8 (1 + 2^-8) S` more (one
    /// bfloat16 rounding of each factor, relative error at most `2^-9` each).
    #[test]
    fn gemm_against_f64() {
        let shapes = [
            (128, 256, 256),
            (128, 256, 512),
            (128, 256, 768),
            (128, 256, 1024),
            (128, 1024, 256),
            (16, 256, 256),
            (1, 17, 5),
            (7, 33, 31),
            (33, 257, 47),
            (45, 100, 70),
            (3, 64, 16),
        ];
        for isa in kernels() {
            for (si, &(m, k, n)) in shapes.iter().enumerate() {
                let x = values(m * k, 1 + si as u64);
                let w = values(n * k, 100 + si as u64);
                let c0 = values(m * n, 200 + si as u64);
                let b = PackedB::from_weight(&w, k, n, isa).unwrap();
                let mut c = c0.clone();
                gemm(&mut c, n, &x, m, k, &b);
                let kp = round_up(k, KPAD) as f64;
                let u = 2f64.powi(-24);
                let mut worst = 0.0f64;
                for i in 0..m {
                    for j in 0..n {
                        let (mut exact_r, mut exact, mut s) = (0.0f64, 0.0f64, 0.0f64);
                        for kk in 0..k {
                            let (a, bw) = (x[i * k + kk], w[j * k + kk]);
                            let (ar, br) = (from_bf16(to_bf16(a)), from_bf16(to_bf16(bw)));
                            exact_r += ar as f64 * br as f64;
                            exact += a as f64 * bw as f64;
                            s += (a as f64 * bw as f64).abs();
                        }
                        let got = c[i * n + j] as f64;
                        let c0v = c0[i * n + j] as f64;
                        let acc_tol = (kp + 2.0) * u * (s + c0v.abs());
                        let err_r = (got - (c0v + exact_r)).abs();
                        assert!(
                            err_r <= acc_tol,
                            "{} {m}x{k}x{n} ({i},{j}): {err_r:e} > {acc_tol:e} (rounded inputs)",
                            isa.label()
                        );
                        let tol = acc_tol + 2f64.powi(-8) * (1.0 + 2f64.powi(-8)) * s;
                        let err = (got - (c0v + exact)).abs();
                        assert!(
                            err <= tol,
                            "{} {m}x{k}x{n} ({i},{j}): {err:e} > {tol:e}",
                            isa.label()
                        );
                        worst = worst.max(err / s.max(1e-30));
                    }
                }
                eprintln!(
                    "{} {m}x{k}x{n}: worst |err| / sum|ab| {worst:.2e}",
                    isa.label()
                );
            }
        }
    }

    /// A row's result does not depend on the other rows or its position (the batch), and
    /// repeats bit for bit.
    #[test]
    fn gemm_rows_independent_and_deterministic() {
        let (m, k, n) = (70, 256, 96);
        let x = values(m * k, 5);
        let w = values(n * k, 6);
        for isa in kernels() {
            let b = PackedB::from_weight(&w, k, n, isa).unwrap();
            let mut all = vec![0.0f32; m * n];
            gemm(&mut all, n, &x, m, k, &b);
            let mut again = vec![0.0f32; m * n];
            gemm(&mut again, n, &x, m, k, &b);
            assert_eq!(all, again, "{}: not deterministic", isa.label());
            for i in [0, 1, 31, 32, 33, 69] {
                let mut one = vec![0.0f32; n];
                gemm(&mut one, n, &x[i * k..(i + 1) * k], 1, k, &b);
                assert_eq!(one, all[i * n..(i + 1) * n], "{} row {i}", isa.label());
            }
            // Rows read through a stride (a column block of a wider buffer).
            let mut wide = vec![0.0f32; m * (k + 9)];
            for i in 0..m {
                wide[i * (k + 9)..i * (k + 9) + k].copy_from_slice(&x[i * k..(i + 1) * k]);
            }
            let mut strided = vec![0.0f32; m * n];
            gemm(&mut strided, n, &wide, m, k + 9, &b);
            assert_eq!(strided, all, "{}: strided rows", isa.label());
        }
    }

    /// The hardware kernels against the emulation: the same arithmetic is intended (pairs,
    /// odd product first); reported, not asserted, as AMX's internal order is not specified.
    #[test]
    fn hardware_vs_emulated() {
        let (m, k, n) = (64, 256, 64);
        let x = values(m * k, 8);
        let w = values(n * k, 9);
        let emu = PackedB::from_weight(&w, k, n, Isa::Emulated).unwrap();
        let mut want = vec![0.0f32; m * n];
        gemm(&mut want, n, &x, m, k, &emu);
        for isa in kernels().into_iter().filter(|&i| i != Isa::Emulated) {
            let b = PackedB::from_weight(&w, k, n, isa).unwrap();
            let mut got = vec![0.0f32; m * n];
            gemm(&mut got, n, &x, m, k, &b);
            let same = got.iter().zip(&want).filter(|(a, b)| a == b).count();
            eprintln!(
                "{}: {same}/{} outputs bit-identical to the emulation",
                isa.label(),
                m * n
            );
        }
    }
}
