//! Every joint's turn from one frame to the next, four joints at a time.
//!
//! Owns [`turns`]: `out[i] = turn(prev[i], cur[i])` for a slice of joints — the geodesic angle
//! of `prev⁻¹·cur` (0 for the same rotation, and for a turn no larger than `min_step`), times
//! `scale`. On x86-64 with AVX2 (checked at run time) four joints go through one set of vector
//! instructions; the arithmetic is [`rotation_angle`]'s, operation for operation and in the
//! same order (no fused multiply-add), so every result is bit for bit the scalar one — which
//! is also what runs for the lanes the vector path does not take (a product with no vector
//! part, or a non-finite input: `atan2`'s own cases) and for the last `len % 4` joints.
//!
//! Invariants: `prev`, `cur` and `out` have the same length; no allocation; pure.

use glam::DQuat;

use crate::core::skeleton::rotation_angle;

/// The angle between two rotations, 0 when it is no more than `min_step`.
#[inline(always)]
pub fn turn(a: DQuat, b: DQuat, min_step: f64) -> f64 {
    let r = rotation_angle(a, b);
    if r <= min_step {
        0.0
    } else {
        r
    }
}

/// `out[i] = turn(prev[i], cur[i], min_step) * scale` for every `i`.
pub fn turns(prev: &[DQuat], cur: &[DQuat], min_step: f64, scale: f64, out: &mut [f64]) {
    let n = out.len().min(prev.len()).min(cur.len());
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 is present (checked just above).
        done = unsafe { avx2::turns(&prev[..n], &cur[..n], min_step, scale, &mut out[..n]) };
    }
    for i in done..n {
        out[i] = turn(prev[i], cur[i], min_step) * scale;
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use glam::DQuat;

    use super::turn;

    /// Four quaternions (x, y, z, w each) as four vectors of one component each.
    #[inline(always)]
    unsafe fn soa(q: &[DQuat]) -> [__m256d; 4] {
        // SAFETY (caller): `q` has at least 4 elements; DQuat is four f64 x, y, z, w.
        let p = q.as_ptr() as *const f64;
        let (r0, r1, r2, r3) = unsafe {
            (
                _mm256_loadu_pd(p),
                _mm256_loadu_pd(p.add(4)),
                _mm256_loadu_pd(p.add(8)),
                _mm256_loadu_pd(p.add(12)),
            )
        };
        // r0 = x0 y0 z0 w0 … ; transpose 4 × 4.
        let t0 = _mm256_unpacklo_pd(r0, r1); // x0 x1 z0 z1
        let t1 = _mm256_unpackhi_pd(r0, r1); // y0 y1 w0 w1
        let t2 = _mm256_unpacklo_pd(r2, r3); // x2 x3 z2 z3
        let t3 = _mm256_unpackhi_pd(r2, r3); // y2 y3 w2 w3
        [
            _mm256_permute2f128_pd(t0, t2, 0x20), // x0 x1 x2 x3
            _mm256_permute2f128_pd(t1, t3, 0x20), // y
            _mm256_permute2f128_pd(t0, t2, 0x31), // z
            _mm256_permute2f128_pd(t1, t3, 0x31), // w
        ]
    }

    /// Whole groups of four; returns how many joints it wrote.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn turns(
        prev: &[DQuat],
        cur: &[DQuat],
        min_step: f64,
        scale: f64,
        out: &mut [f64],
    ) -> usize {
        let n = out.len() / 4 * 4;
        let set = |v: f64| _mm256_set1_pd(v);
        let sign = set(-0.0);
        let (p, q) = (crate::core::skeleton::ATAN_P, crate::core::skeleton::ATAN_Q);
        let inf = set(f64::INFINITY);
        let zero = _mm256_setzero_pd();
        let mut i = 0;
        while i < n {
            // SAFETY: i + 4 ≤ n ≤ every slice's length.
            let [ax, ay, az, aw] = unsafe { soa(&prev[i..i + 4]) };
            let [bx, by, bz, bw] = unsafe { soa(&cur[i..i + 4]) };
            // a == b component-wise, as DQuat's PartialEq (NaN unequal, −0 = +0).
            let same = _mm256_and_pd(
                _mm256_and_pd(
                    _mm256_cmp_pd::<_CMP_EQ_OQ>(ax, bx),
                    _mm256_cmp_pd::<_CMP_EQ_OQ>(ay, by),
                ),
                _mm256_and_pd(
                    _mm256_cmp_pd::<_CMP_EQ_OQ>(az, bz),
                    _mm256_cmp_pd::<_CMP_EQ_OQ>(aw, bw),
                ),
            );
            // conjugate(a) · b, as glam's mul_quat, term by term in its order.
            let (x0, y0, z0, w0) = (
                _mm256_xor_pd(ax, sign),
                _mm256_xor_pd(ay, sign),
                _mm256_xor_pd(az, sign),
                aw,
            );
            let m = _mm256_mul_pd;
            let dx = _mm256_sub_pd(
                _mm256_add_pd(_mm256_add_pd(m(w0, bx), m(x0, bw)), m(y0, bz)),
                m(z0, by),
            );
            let dy = _mm256_add_pd(
                _mm256_add_pd(_mm256_sub_pd(m(w0, by), m(x0, bz)), m(y0, bw)),
                m(z0, bx),
            );
            let dz = _mm256_add_pd(
                _mm256_sub_pd(_mm256_add_pd(m(w0, bz), m(x0, by)), m(y0, bx)),
                m(z0, bw),
            );
            let dw = _mm256_sub_pd(
                _mm256_sub_pd(_mm256_sub_pd(m(w0, bw), m(x0, bx)), m(y0, by)),
                m(z0, bz),
            );
            // y = |xyz| (DVec3::length: sqrt of ((x·x + y·y) + z·z)), x = |w|.
            let y = _mm256_sqrt_pd(_mm256_add_pd(
                _mm256_add_pd(m(dx, dx), m(dy, dy)),
                m(dz, dz),
            ));
            let x = _mm256_andnot_pd(sign, dw);
            // atan2_nonneg's own cases (y = 0, non-finite) and the same rotation: scalar.
            let regular = _mm256_and_pd(
                _mm256_and_pd(
                    _mm256_cmp_pd::<_CMP_GT_OQ>(y, zero),
                    _mm256_cmp_pd::<_CMP_LT_OQ>(y, inf),
                ),
                _mm256_cmp_pd::<_CMP_LT_OQ>(x, inf),
            );
            // The lanes neither the same rotation (0, below) nor regular.
            let scalar_lanes = !(_mm256_movemask_pd(same) | _mm256_movemask_pd(regular)) & 0b1111;
            // Range reduction: all three, then the one each lane takes.
            let big = _mm256_cmp_pd::<_CMP_GT_OQ>(y, m(set(2.414_213_562_373_095), x));
            let small = _mm256_cmp_pd::<_CMP_LE_OQ>(y, m(set(0.66), x));
            let t_big = _mm256_div_pd(_mm256_xor_pd(x, sign), y);
            let t_small = _mm256_div_pd(y, x);
            let t_mid = _mm256_div_pd(_mm256_sub_pd(y, x), _mm256_add_pd(y, x));
            let pick = |b: __m256d, s: __m256d, mid: __m256d| {
                _mm256_blendv_pd(_mm256_blendv_pd(mid, s, small), b, big)
            };
            let t = pick(t_big, t_small, t_mid);
            let a = pick(
                set(std::f64::consts::FRAC_PI_2),
                zero,
                set(std::f64::consts::FRAC_PI_4),
            );
            let more = pick(
                set(crate::core::skeleton::ATAN_MOREBITS),
                zero,
                set(0.5 * crate::core::skeleton::ATAN_MOREBITS),
            );
            let z = m(t, t);
            let ad = _mm256_add_pd;
            let pz = ad(
                m(
                    ad(
                        m(ad(m(ad(m(set(p[0]), z), set(p[1])), z), set(p[2])), z),
                        set(p[3]),
                    ),
                    z,
                ),
                set(p[4]),
            );
            let qz = ad(
                m(
                    ad(
                        m(
                            ad(m(ad(m(ad(z, set(q[0])), z), set(q[1])), z), set(q[2])),
                            z,
                        ),
                        set(q[3]),
                    ),
                    z,
                ),
                set(q[4]),
            );
            let inner = ad(ad(m(t, _mm256_div_pd(m(z, pz), qz)), t), more);
            let angle = m(set(2.0), ad(a, inner));
            // turn(): no more than min_step (and the same rotation) is 0.
            let moved = _mm256_cmp_pd::<_CMP_GT_OQ>(angle, set(min_step));
            let r = m(
                _mm256_andnot_pd(same, _mm256_and_pd(angle, moved)),
                set(scale),
            );
            // SAFETY: i + 4 ≤ out.len().
            unsafe { _mm256_storeu_pd(out.as_mut_ptr().add(i), r) };
            if scalar_lanes != 0 {
                for k in 0..4 {
                    if scalar_lanes & (1 << k) != 0 {
                        out[i + k] = turn(prev[i + k], cur[i + k], min_step) * scale;
                    }
                }
            }
            i += 4;
        }
        n
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bit for bit the scalar turn, over random rotations and the cases with their own
    /// branches: the same rotation, its negation (a turn of 0 by another path), tiny and
    /// half turns, each of the three range reductions, turns at and around `min_step`, NaN and
    /// infinity, zero quaternions; every length 0–13 (the tail after the groups of four).
    #[test]
    fn four_at_a_time_is_the_scalar_turn_bit_for_bit() {
        let mut rng = crate::core::XorShift(0x2545_f491_4f6c_dd1d);
        let mut rnd = || rng.unit() * 2.0 - 1.0;
        let mut a = Vec::new();
        let mut b = Vec::new();
        for k in 0..4000 {
            let q = DQuat::from_xyzw(rnd(), rnd(), rnd(), rnd()).normalize();
            // Half the angle is atan(|xyz| / |w|): around 0.66 and tan 3π/8 the reduction
            // changes.
            let near = |c: f64, r: f64| 2.0 * c.atan() * (1.0 + 0.02 * r);
            let angle = match k % 8 {
                0 => 1e-9,
                1 => 1e-4 * rnd().abs(),
                2 => 0.3 * rnd(),
                3 => near(0.66, rnd()),
                4 => near(2.414_213_562_373_095, rnd()),
                5 => 2.9,
                _ => 3.0 * rnd(),
            };
            let axis = glam::DVec3::new(rnd(), rnd(), rnd()).normalize();
            let r = q * DQuat::from_axis_angle(axis, angle);
            a.push(q);
            b.push(match k % 23 {
                0 => q,
                1 => -q,
                2 => DQuat::from_xyzw(f64::NAN, 0.0, 0.0, 1.0),
                3 => DQuat::from_xyzw(f64::INFINITY, 0.0, 0.0, 1.0),
                4 => DQuat::from_xyzw(0.0, 0.0, 0.0, 0.0),
                5 => DQuat::from_xyzw(0.0, 0.0, 0.0, -0.0),
                _ => r,
            });
        }
        for min_step in [0.0, 1e-6, 0.01, 0.5] {
            for len in (0..14).chain([a.len()]) {
                let mut fast = vec![f64::NAN; len];
                turns(&a[..len], &b[..len], min_step, 100.0, &mut fast);
                for i in 0..len {
                    let slow = turn(a[i], b[i], min_step) * 100.0;
                    assert_eq!(
                        fast[i].to_bits(),
                        slow.to_bits(),
                        "joint {i} of {len}, min_step {min_step}: {} vs {slow} ({:?} → {:?})",
                        fast[i],
                        a[i],
                        b[i]
                    );
                }
            }
        }
    }
}
