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
