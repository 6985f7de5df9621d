//! Skeletons and poses: joint names, parents, offsets and channel layout, and the
//! BVH rotation convention (channels apply in file order, intrinsic).
//!
//! Owns: [`Skeleton`], [`Joint`], [`Channel`], [`Pose`], Euler → quaternion conversion and
//! forward kinematics. Pure and allocation-light; knows nothing of files or sockets.
//!
//! Invariants: joints are stored in file (depth-first) order, so a parent always comes
//! before its children; `Joint::first_channel` indexes the joint's values in a frame.
//! Everything is f64: per-frame rotation angles at 100–120 Hz are tiny, and the speed
//! estimate needs the precision.

use glam::{DMat4, DQuat, DVec3};

/// One channel of a frame: the six BVH channels, and the four components of a unit
/// quaternion (`QuatX QuatY QuatZ QuatW`, in that order), which BVH cannot spell — live VMC
/// streams carry rotations as quaternions, and keeping them so costs no trigonometry and
/// loses nothing. Such a skeleton is written to BVH through [`Skeleton::bvh_layout`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Channel {
    Xposition,
    Yposition,
    Zposition,
    Xrotation,
    Yrotation,
    Zrotation,
    QuatX,
    QuatY,
    QuatZ,
    QuatW,
}

impl Channel {
    /// Parses a channel name exactly as BVH spells it (case-insensitive, as some exporters
    /// write `XPOSITION`).
    pub fn parse(s: &str) -> Option<Channel> {
        Some(match s.to_ascii_lowercase().as_str() {
            "xposition" => Channel::Xposition,
            "yposition" => Channel::Yposition,
            "zposition" => Channel::Zposition,
            "xrotation" => Channel::Xrotation,
            "yrotation" => Channel::Yrotation,
            "zrotation" => Channel::Zrotation,
            _ => return None,
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Channel::Xposition => "Xposition",
            Channel::Yposition => "Yposition",
            Channel::Zposition => "Zposition",
            Channel::Xrotation => "Xrotation",
            Channel::Yrotation => "Yrotation",
            Channel::Zrotation => "Zrotation",
            Channel::QuatX => "QuatX",
            Channel::QuatY => "QuatY",
            Channel::QuatZ => "QuatZ",
            Channel::QuatW => "QuatW",
        }
    }

    /// A rotation channel: an Euler angle or a quaternion component.
    pub fn is_rotation(self) -> bool {
        !matches!(
            self,
            Channel::Xposition | Channel::Yposition | Channel::Zposition
        )
    }

    /// A quaternion component.
    pub fn is_quat(self) -> bool {
        matches!(
            self,
            Channel::QuatX | Channel::QuatY | Channel::QuatZ | Channel::QuatW
        )
    }

    /// 0, 1 or 2 for the X, Y or Z axis; 3 for a quaternion's W.
    pub fn axis(self) -> usize {
        match self {
            Channel::Xposition | Channel::Xrotation | Channel::QuatX => 0,
            Channel::Yposition | Channel::Yrotation | Channel::QuatY => 1,
            Channel::Zposition | Channel::Zrotation | Channel::QuatZ => 2,
            Channel::QuatW => 3,
        }
    }
}

/// The channels of a joint that carries its position and a quaternion.
pub const POSITION_QUAT: [Channel; 7] = [
    Channel::Xposition,
    Channel::Yposition,
    Channel::Zposition,
    Channel::QuatX,
    Channel::QuatY,
    Channel::QuatZ,
    Channel::QuatW,
];

/// The Euler order a quaternion joint is written to BVH in (`Zrotation Xrotation Yrotation`).
const QUAT_AS_EULER: [Channel; 3] = [Channel::Zrotation, Channel::Xrotation, Channel::Yrotation];

/// One joint of a skeleton (ROOT or JOINT; End Sites are kept on their parent).
#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    pub name: String,
    pub parent: Option<usize>,
    pub offset: DVec3,
    pub channels: Vec<Channel>,
    /// Index of this joint's first value in a frame line.
    pub first_channel: usize,
    /// The End Site offset, when the joint has one.
    pub end_site: Option<DVec3>,
}

impl Joint {
    pub fn has_rotation(&self) -> bool {
        self.channels.iter().any(|c| c.is_rotation())
    }
    pub fn has_position(&self) -> bool {
        self.channels.iter().any(|c| !c.is_rotation())
    }
    pub fn has_quat(&self) -> bool {
        self.channels.iter().any(|c| c.is_quat())
    }
}

/// A hierarchy of joints in depth-first file order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Skeleton {
    pub joints: Vec<Joint>,
}

impl Skeleton {
    /// Values on one frame line.
    pub fn channel_count(&self) -> usize {
        self.joints.iter().map(|j| j.channels.len()).sum()
    }

    pub fn find(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    /// Indices of the joints that carry rotation channels, in file order.
    pub fn rotating_joints(&self) -> Vec<usize> {
        (0..self.joints.len())
            .filter(|&i| self.joints[i].has_rotation())
            .collect()
    }

    /// The largest distance from the root to any joint or end site in the rest pose
    /// (offsets only): a body-size scale in file units.
    pub fn rest_extent(&self) -> f64 {
        let mut world = vec![DVec3::ZERO; self.joints.len()];
        let mut extent: f64 = 0.0;
        for (i, j) in self.joints.iter().enumerate() {
            let base = j.parent.map_or(DVec3::ZERO, |p| world[p]);
            world[i] = if j.parent.is_some() {
                base + j.offset
            } else {
                DVec3::ZERO
            };
            extent = extent.max(world[i].length());
            if let Some(e) = j.end_site {
                extent = extent.max((world[i] + e).length());
            }
        }
        extent
    }

    /// This skeleton as BVH can write it: each quaternion joint's four components become
    /// `Zrotation Xrotation Yrotation` (the skeleton itself when it has none); frames are
    /// converted with [`Skeleton::bvh_values`].
    pub fn bvh_layout(&self) -> Skeleton {
        let mut first = 0;
        Skeleton {
            joints: self
                .joints
                .iter()
                .map(|j| {
                    let mut j = j.clone();
                    if j.has_quat() {
                        let mut ch: Vec<Channel> = j
                            .channels
                            .iter()
                            .copied()
                            .filter(|c| !c.is_rotation())
                            .collect();
                        ch.extend_from_slice(&QUAT_AS_EULER);
                        j.channels = ch;
                    }
                    j.first_channel = first;
                    first += j.channels.len();
                    j
                })
                .collect(),
        }
    }

    /// One frame of this skeleton's values in `bvh`'s layout (from [`Skeleton::bvh_layout`]).
    pub fn bvh_values(&self, bvh: &Skeleton, values: &[f64], out: &mut Vec<f64>) {
        bvh.values_from_pose(&self.pose(values), None, out);
    }

    /// Whether any joint carries quaternion channels (and so needs [`Skeleton::bvh_layout`]
    /// to be written as BVH).
    pub fn has_quat(&self) -> bool {
        self.joints.iter().any(|j| j.has_quat())
    }

    /// Decodes one frame line into a pose.
    pub fn pose(&self, values: &[f64]) -> Pose {
        let mut pose = Pose::default();
        self.pose_into(values, &mut pose);
        pose
    }

    /// Decodes one frame line into `pose`, reusing its storage.
    pub fn pose_into(&self, values: &[f64], pose: &mut Pose) {
        pose.translations.clear();
        pose.rotations.clear();
        for j in &self.joints {
            let v = &values[j.first_channel..j.first_channel + j.channels.len()];
            let (t, r) = joint_transform(j, v);
            pose.translations.push(t);
            pose.rotations.push(r);
        }
    }

    /// Whether every joint has the live VMC layout (`POSITION_QUAT`), so
    /// [`Skeleton::pose_into_vmc`] may be used.
    pub fn is_vmc_layout(&self) -> bool {
        self.joints
            .iter()
            .enumerate()
            .all(|(i, j)| j.channels == POSITION_QUAT && j.first_channel == 7 * i)
    }

    /// [`Skeleton::pose_into`], by [`Skeleton::pose_into_vmc`] when `vmc_layout` — what
    /// [`is_vmc_layout`](Skeleton::is_vmc_layout) said, asked once by the caller (asking walks
    /// every joint's channels).
    #[inline]
    pub fn pose_into_known(&self, values: &[f64], vmc_layout: bool, pose: &mut Pose) {
        if vmc_layout {
            self.pose_into_vmc(values, pose);
        } else {
            self.pose_into(values, pose);
        }
    }

    /// [`Skeleton::pose_into`] for a skeleton whose [`is_vmc_layout`](Skeleton::is_vmc_layout)
    /// holds: the same pose, by a walk over rows of seven values without looking at channels.
    pub fn pose_into_vmc(&self, values: &[f64], pose: &mut Pose) {
        debug_assert!(self.is_vmc_layout());
        pose.translations.clear();
        pose.rotations.clear();
        for v in values.chunks_exact(7).take(self.joints.len()) {
            pose.translations.push(DVec3::new(v[0], v[1], v[2]));
            pose.rotations.push(unit_quat(v[3], v[4], v[5], v[6]));
        }
    }

    /// Encodes a pose into channel values in the skeleton's layout (degrees for Euler
    /// angles). With a `reference` frame, each angle is unwrapped toward the reference's
    /// (±360°) and each quaternion takes the sign nearer the reference's (q and −q are one
    /// rotation; the nearer keeps the curves continuous).
    pub fn values_from_pose(&self, pose: &Pose, reference: Option<&[f64]>, out: &mut Vec<f64>) {
        out.clear();
        for (i, j) in self.joints.iter().enumerate() {
            let rot_order: Vec<usize> = j
                .channels
                .iter()
                .filter(|c| c.is_rotation() && !c.is_quat())
                .map(|c| c.axis())
                .collect();
            let angles = quat_to_euler(pose.rotations[i], &rot_order);
            let q = pose.rotations[i].to_array();
            let near = |ci: usize| reference.map(|r| r[j.first_channel + ci]);
            let dot: f64 = j
                .channels
                .iter()
                .enumerate()
                .filter(|(_, c)| c.is_quat())
                .filter_map(|(ci, c)| near(ci).map(|r| q[c.axis()] * r))
                .sum();
            let sign = if dot < 0.0 { -1.0 } else { 1.0 };
            let mut k = 0;
            for (ci, c) in j.channels.iter().enumerate() {
                if c.is_quat() {
                    out.push(sign * q[c.axis()]);
                } else if c.is_rotation() {
                    let deg = angles[k].to_degrees();
                    k += 1;
                    out.push(match near(ci) {
                        Some(r) => deg + 360.0 * ((r - deg) / 360.0).round(),
                        None => deg,
                    });
                } else {
                    out.push(pose.translations[i][c.axis()]);
                }
            }
        }
    }

    /// World positions of every joint (forward kinematics):
    /// `world = parent_world · T(translation) · R(rotation)`.
    /// Every joint's world position and rotation under `pose` (forward kinematics by
    /// quaternions, parents before children), into `world` and `world_rot` (cleared first).
    pub fn world_transforms(
        &self,
        pose: &Pose,
        world: &mut Vec<DVec3>,
        world_rot: &mut Vec<DQuat>,
    ) {
        world.clear();
        world_rot.clear();
        for (i, j) in self.joints.iter().enumerate() {
            let (t, r) = (pose.translations[i], pose.rotations[i]);
            let (p, q) = match j.parent {
                Some(pa) => (world[pa] + world_rot[pa] * t, world_rot[pa] * r),
                None => (t, r),
            };
            world.push(p);
            world_rot.push(q);
        }
    }

    pub fn world_positions(&self, pose: &Pose, out: &mut Vec<DVec3>) {
        let mut mats: Vec<DMat4> = Vec::with_capacity(self.joints.len());
        out.clear();
        for (i, j) in self.joints.iter().enumerate() {
            let local = DMat4::from_rotation_translation(pose.rotations[i], pose.translations[i]);
            let m = match j.parent {
                Some(p) => mats[p] * local,
                None => local,
            };
            out.push(m.w_axis.truncate());
            mats.push(m);
        }
    }
}

/// The local translation and rotation of one joint from its channel values.
/// A joint with position channels takes its translation from them (missing axes 0),
/// replacing its OFFSET, as Blender's importer reads them.
#[inline]
pub fn joint_transform(j: &Joint, v: &[f64]) -> (DVec3, DQuat) {
    // The live VMC layout, as received: no channel walk, no trigonometry.
    if j.channels == POSITION_QUAT {
        return (
            DVec3::new(v[0], v[1], v[2]),
            unit_quat(v[3], v[4], v[5], v[6]),
        );
    }
    let mut t = if j.has_position() {
        DVec3::ZERO
    } else {
        j.offset
    };
    let mut r = DQuat::IDENTITY;
    let mut q = [0.0; 4];
    let mut quat = false;
    for (c, &x) in j.channels.iter().zip(v) {
        if c.is_quat() {
            q[c.axis()] = x;
            quat = true;
        } else if c.is_rotation() {
            r = then_axis(r, c.axis(), x.to_radians());
        } else {
            t[c.axis()] = x;
        }
    }
    if quat {
        r = unit_quat(q[0], q[1], q[2], q[3]);
    }
    (t, r)
}

/// How far a quaternion's squared length may be from 1 and still count as unit, kept as
/// received: an f32 rounding of a unit quaternion is within 1.2e-7 (4 components, half an
/// ULP each), a sender's own f32 normalisation within a few times that.
pub const UNIT_QUAT_TOLERANCE: f64 = 1e-6;

/// A received quaternion as a unit one: kept exactly when it is unit to f32 precision (as
/// senders send them), normalised otherwise; zero or non-finite is the rest pose.
#[inline]
fn unit_quat(x: f64, y: f64, z: f64, w: f64) -> DQuat {
    let q = DQuat::from_xyzw(x, y, z, w);
    let len2 = q.length_squared();
    if (len2 - 1.0).abs() < UNIT_QUAT_TOLERANCE {
        q
    } else if len2 > 1e-12 && len2.is_finite() {
        q * (1.0 / len2.sqrt())
    } else {
        DQuat::IDENTITY
    }
}

/// The rotation by `angle` radians about axis 0 (X), 1 (Y) or 2 (Z).
pub fn axis_rotation(axis: usize, angle: f64) -> DQuat {
    let (s, c) = sin_cos(angle * 0.5);
    match axis {
        0 => DQuat::from_xyzw(s, 0.0, 0.0, c),
        1 => DQuat::from_xyzw(0.0, s, 0.0, c),
        _ => DQuat::from_xyzw(0.0, 0.0, s, c),
    }
}

/// `q · axis_rotation(axis, angle)` without multiplying by the rotation's three zeros (each
/// component is the same two products and one rounding as the full product).
#[inline(always)]
fn then_axis(q: DQuat, axis: usize, angle: f64) -> DQuat {
    let (s, c) = sin_cos(angle * 0.5);
    let (x, y, z, w) = (q.x, q.y, q.z, q.w);
    match axis {
        0 => DQuat::from_xyzw(w * s + x * c, y * c + z * s, z * c - y * s, w * c - x * s),
        1 => DQuat::from_xyzw(x * c - z * s, w * s + y * c, z * c + x * s, w * c - y * s),
        _ => DQuat::from_xyzw(x * c + y * s, y * c - x * s, w * s + z * c, w * c - z * s),
    }
}

/// `x.sin_cos()` within 2 ulp of libm for |x| ≤ 1e5 (libm beyond): Cephes' `sin`/`cos` —
/// reduction by π/4 in three parts, then degree-6/7 polynomials — inlined. Every Euler
/// channel of every frame goes through here, three per joint (callgrind: libm's took ~80
/// instructions a call).
#[inline(always)]
pub fn sin_cos(x: f64) -> (f64, f64) {
    const S: [f64; 6] = [
        1.589_623_015_765_465_7e-10,
        -2.505_074_776_285_780_7e-8,
        2.755_731_362_138_572_4e-6,
        -1.984_126_982_958_953_7e-4,
        8.333_333_333_322_118e-3,
        -1.666_666_666_666_663e-1,
    ];
    const C: [f64; 6] = [
        -1.135_853_652_138_768_2e-11,
        2.087_570_084_197_473_3e-9,
        -2.755_731_417_929_673_6e-7,
        2.480_158_728_885_171e-5,
        -1.388_888_888_887_305_6e-3,
        4.166_666_666_666_659e-2,
    ];
    const DP1: f64 = 7.853_981_554_508_209e-1;
    const DP2: f64 = 7.946_627_356_147_928e-9;
    const DP3: f64 = 3.061_616_997_868_383e-17;
    let a = x.abs();
    if a.is_nan() || a > 1e5 {
        return x.sin_cos();
    }
    // Octant: j = round-down-to-even of a / (π/4).
    let mut j = (a * std::f64::consts::FRAC_2_PI * 2.0) as u64;
    let mut y = j as f64;
    if j & 1 == 1 {
        j += 1;
        y += 1.0;
    }
    let j = j & 7;
    let z = ((a - y * DP1) - y * DP2) - y * DP3;
    let zz = z * z;
    let sp =
        z + z * zz * (((((S[0] * zz + S[1]) * zz + S[2]) * zz + S[3]) * zz + S[4]) * zz + S[5]);
    let cp = 1.0 - 0.5 * zz
        + zz * zz * (((((C[0] * zz + C[1]) * zz + C[2]) * zz + C[3]) * zz + C[4]) * zz + C[5]);
    let (mut s, mut c) = match j {
        0 => (sp, cp),
        2 => (cp, -sp),
        4 => (-sp, -cp),
        _ => (-cp, sp),
    };
    if x < 0.0 {
        s = -s;
    }
    if s == 0.0 {
        s = 0.0 * x.signum();
    }
    c += 0.0;
    (s, c)
}

/// Euler angles (radians) applied in the listed axis order, intrinsic:
/// order `[2, 0, 1]` (`Zrotation Xrotation Yrotation`) gives R = Rz·Rx·Ry.
pub fn euler_to_quat(order: &[usize], angles: &[f64]) -> DQuat {
    order
        .iter()
        .zip(angles)
        .fold(DQuat::IDENTITY, |q, (&a, &x)| q * axis_rotation(a, x))
}

/// The inverse of [`euler_to_quat`] for a full three-axis order (each axis once); for
/// fewer rotation channels the angles are recovered exactly only if the rotation lies in
/// the span of those axes. Angles in radians.
pub fn quat_to_euler(q: DQuat, order: &[usize]) -> Vec<f64> {
    match order.len() {
        0 => Vec::new(),
        1 => vec![2.0 * q.xyz()[order[0]].atan2(q.w)],
        3 if order[0] != order[1] && order[1] != order[2] && order[0] != order[2] => {
            euler3(q, [order[0], order[1], order[2]])
        }
        _ => {
            // Unusual layouts (two axes, repeated axes): least surprise is to recover the
            // first three distinct axes and give the rest zero.
            let mut out = vec![0.0; order.len()];
            if order.len() >= 2 {
                let rest = (0..3)
                    .find(|a| *a != order[0] && *a != order[1])
                    .unwrap_or(0);
                let e = euler3(q, [order[0], order[1], rest]);
                out[0] = e[0];
                out[1] = e[1];
            }
            out
        }
    }
}

/// Intrinsic Tait–Bryan decomposition R = R_i(a)·R_j(b)·R_k(c) for distinct axes i, j, k.
fn euler3(q: DQuat, [i, j, k]: [usize; 3]) -> Vec<f64> {
    let m = glam::DMat3::from_quat(q);
    // m.col(c)[r] is element (r, c).
    let e = |r: usize, c: usize| m.col(c)[r];
    // Parity: +1 for cyclic (XYZ, YZX, ZXY), −1 otherwise.
    let sign = if (j + 3 - i) % 3 == 1 { 1.0 } else { -1.0 };
    let sb = (sign * e(i, k)).clamp(-1.0, 1.0);
    let b = sb.asin();
    let (a, c);
    if sb.abs() < 1.0 - 1e-12 {
        a = (-sign * e(j, k)).atan2(e(k, k));
        c = (-sign * e(i, j)).atan2(e(i, i));
    } else {
        // Gimbal lock: put the whole remaining rotation into the first angle.
        a = (sign * e(k, j)).atan2(e(j, j));
        c = 0.0;
    }
    vec![a, b, c]
}

/// A pose: the local translation and rotation of every joint, in skeleton order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Pose {
    pub translations: Vec<DVec3>,
    pub rotations: Vec<DQuat>,
}

impl Pose {
    /// Interpolates two poses of the same skeleton: slerp for rotations, lerp for
    /// translations.
    pub fn lerp(&self, other: &Pose, t: f64, out: &mut Pose) {
        out.translations.clear();
        out.rotations.clear();
        for i in 0..self.rotations.len() {
            out.translations
                .push(self.translations[i].lerp(other.translations[i], t));
            out.rotations
                .push(self.rotations[i].slerp(other.rotations[i], t));
        }
    }
}

/// The angle in radians of the rotation taking `a` to `b`, computed stably for tiny angles
/// (`2·atan2(|xyz|, |w|)` of `a⁻¹·b`).
#[inline(always)]
pub fn rotation_angle(a: DQuat, b: DQuat) -> f64 {
    // The same rotation is no motion: exactly 0 (the product below leaves ~1e-18 of rounding,
    // which a zero-tolerance rule reads as acceleration and keys a joint that never moves).
    if a == b {
        return 0.0;
    }
    let d = a.conjugate() * b;
    2.0 * atan2_nonneg(d.xyz().length(), d.w.abs())
}

/// [`atan2_nonneg`]'s rational approximation (Cephes' `atan`): numerator, denominator, and
/// the low bits of π/2 (also used by [`crate::core::turns`], four joints at a time).
pub(crate) const ATAN_P: [f64; 5] = [
    -8.750_608_600_031_904e-1,
    -1.615_753_718_733_365e1,
    -7.500_855_792_314_705e1,
    -1.228_866_684_490_136_2e2,
    -6.485_021_904_942_025e1,
];
pub(crate) const ATAN_Q: [f64; 5] = [
    2.485_846_490_142_306_3e1,
    1.650_270_098_316_988_6e2,
    4.328_810_604_912_903e2,
    4.853_903_996_359_137e2,
    1.945_506_571_482_614e2,
];
pub(crate) const ATAN_MOREBITS: f64 = 6.123_233_995_736_766e-17;

/// `y.atan2(x)` for `y, x ≥ 0`, within 1e-15 (relative) of libm and about four times
/// fewer instructions (callgrind: 127 per call in libm's): Cephes' `atan` — range reduction
/// at tan 3π/8 and 0.66, then a 4/5 rational in t² — inlined. Every joint's speed on every
/// frame goes through here.
#[inline(always)]
pub fn atan2_nonneg(y: f64, x: f64) -> f64 {
    const P: [f64; 5] = ATAN_P;
    const Q: [f64; 5] = ATAN_Q;
    const MOREBITS: f64 = ATAN_MOREBITS;
    if !(y > 0.0 && y.is_finite() && x.is_finite()) {
        return y.atan2(x);
    }
    let (a, t, more) = if y > 2.414_213_562_373_095 * x {
        (std::f64::consts::FRAC_PI_2, -x / y, MOREBITS)
    } else if y <= 0.66 * x {
        (0.0, y / x, 0.0)
    } else {
        (
            std::f64::consts::FRAC_PI_4,
            (y - x) / (y + x),
            0.5 * MOREBITS,
        )
    };
    let z = t * t;
    let p = (((P[0] * z + P[1]) * z + P[2]) * z + P[3]) * z + P[4];
    let q = ((((z + Q[0]) * z + Q[1]) * z + Q[2]) * z + Q[3]) * z + Q[4];
    a + (t * (z * p / q) + t + more)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DMat3;

    #[test]
    fn sin_cos_matches_libm() {
        let mut rng = crate::core::XorShift(0x9e37_79b9_7f4a_7c15);
        let mut rnd = || rng.unit();
        let ulp = |a: f64, b: f64| (a - b).abs() / f64::EPSILON / b.abs().max(f64::MIN_POSITIVE);
        let mut worst: f64 = 0.0;
        for i in 0..400_000 {
            // Half angles of Euler channels (±720°), small ones, and a few large.
            let x = match i % 4 {
                0 => (rnd() - 0.5) * 4.0 * std::f64::consts::PI,
                1 => (rnd() - 0.5) * 1e-3,
                2 => (rnd() - 0.5) * 2e3,
                _ => (rnd() - 0.5) * 1e5,
            };
            let (s, c) = sin_cos(x);
            let (ws, wc) = x.sin_cos();
            // Relative to the larger of the pair: what a rotation's components see.
            let scale = ws.abs().max(wc.abs());
            worst = worst.max(ulp(s, ws) * ws.abs().max(f64::MIN_POSITIVE) / scale);
            worst = worst.max(ulp(c, wc) * wc.abs().max(f64::MIN_POSITIVE) / scale);
        }
        assert!(worst <= 2.0, "worst {worst} ulp");
        for x in [0.0, -0.0, 1e300, f64::NAN, f64::INFINITY] {
            let (s, c) = sin_cos(x);
            let (ws, wc) = x.sin_cos();
            assert!(
                s.to_bits() == ws.to_bits() || (s.is_nan() && ws.is_nan()),
                "{x}"
            );
            assert!(c == wc || (c.is_nan() && wc.is_nan()), "{x}");
        }
    }

    #[test]
    fn then_axis_is_the_full_product() {
        let q = DQuat::from_xyzw(0.3, -0.5, 0.2, 0.78).normalize();
        for axis in 0..3 {
            for a in [-2.0, -0.3, 0.0, 0.7, 3.0] {
                let want = q * axis_rotation(axis, a);
                let got = then_axis(q, axis, a);
                assert!((got - want).length() < 1e-15, "{axis} {a}: {got} vs {want}");
            }
        }
    }

    #[test]
    fn atan2_nonneg_matches_libm() {
        let mut worst: f64 = 0.0;
        let mut rng = crate::core::XorShift(0x2545_f491_4f6c_dd1d);
        let mut rnd = || rng.unit();
        for i in 0..200_000 {
            // Magnitudes from 1e-12 to 1e3: the tiny per-frame angles included.
            let y = rnd() * 10f64.powf(rnd() * 15.0 - 12.0);
            let x = if i % 7 == 0 { rnd() * 1e-3 } else { rnd() };
            let want = y.atan2(x);
            worst = worst.max((atan2_nonneg(y, x) - want).abs() / want.max(f64::MIN_POSITIVE));
        }
        assert!(worst < 1e-15, "worst relative error {worst:e}");
        assert_eq!(atan2_nonneg(0.0, 1.0), 0.0);
        assert_eq!(atan2_nonneg(0.0, 0.0), 0.0);
        assert_eq!(atan2_nonneg(1.0, 0.0), std::f64::consts::FRAC_PI_2);
        assert!((atan2_nonneg(1.0, 1.0) - std::f64::consts::FRAC_PI_4).abs() < 1e-16);
        assert!(atan2_nonneg(f64::NAN, 1.0).is_nan());
    }

    /// A quaternion skeleton (live VMC layout) decodes its quaternions as sent, and writes to
    /// BVH as Euler channels that decode to the same rotations.
    #[test]
    fn quaternion_joints_decode_as_sent_and_write_as_euler() {
        let joint = |name: &str, parent, first| Joint {
            name: name.into(),
            parent,
            offset: DVec3::ZERO,
            channels: POSITION_QUAT.to_vec(),
            first_channel: first,
            end_site: None,
        };
        let sk = Skeleton {
            joints: vec![joint("Root", None, 0), joint("Head", Some(0), 7)],
        };
        let q = euler_to_quat(&[2, 0, 1], &[0.3, -1.1, 2.0]);
        let values = [
            1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0, // root: rest
            0.5, 0.0, 0.0, q.x, q.y, q.z, q.w,
        ];
        let pose = sk.pose(&values);
        assert_eq!(pose.rotations[1], q, "a unit quaternion is kept exactly");
        assert_eq!(pose.translations[0], DVec3::new(1.0, 2.0, 3.0));
        // Not unit, zero: normalised, rest.
        let mut v2 = values;
        v2[10..14].copy_from_slice(&[0.0, 0.0, 0.0, 2.0]);
        v2[3..7].copy_from_slice(&[0.0; 4]);
        let p2 = sk.pose(&v2);
        assert_eq!(
            (p2.rotations[0], p2.rotations[1]),
            (DQuat::IDENTITY, DQuat::IDENTITY)
        );

        let bvh = sk.bvh_layout();
        assert_eq!(bvh.channel_count(), 12);
        assert!(bvh.joints.iter().all(|j| !j.has_quat()));
        let mut out = Vec::new();
        sk.bvh_values(&bvh, &values, &mut out);
        let back = bvh.pose(&out);
        assert!(rotation_angle(back.rotations[1], q) < 1e-9);
        assert_eq!(back.translations[1], DVec3::new(0.5, 0.0, 0.0));
        let mut text = Vec::new();
        assert!(crate::bvh::write_header(&mut text, &sk, 0, 0.01).is_err());
        assert!(crate::bvh::write_header(&mut text, &bvh, 0, 0.01).is_ok());
    }

    fn rx(a: f64) -> DMat3 {
        let (s, c) = a.sin_cos();
        DMat3::from_cols_array(&[1.0, 0.0, 0.0, 0.0, c, s, 0.0, -s, c])
    }
    fn ry(a: f64) -> DMat3 {
        let (s, c) = a.sin_cos();
        DMat3::from_cols_array(&[c, 0.0, -s, 0.0, 1.0, 0.0, s, 0.0, c])
    }
    fn rz(a: f64) -> DMat3 {
        let (s, c) = a.sin_cos();
        DMat3::from_cols_array(&[c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0])
    }
    fn close(a: DMat3, b: DMat3) -> bool {
        a.to_cols_array()
            .iter()
            .zip(b.to_cols_array())
            .all(|(x, y)| (x - y).abs() < 1e-12)
    }

    #[test]
    fn zxy_is_rz_rx_ry_intrinsic() {
        let (z, x, y) = (0.3, -1.1, 2.0);
        let q = euler_to_quat(&[2, 0, 1], &[z, x, y]);
        assert!(close(DMat3::from_quat(q), rz(z) * rx(x) * ry(y)));
    }

    #[test]
    fn every_order_matches_independent_matrices() {
        let mats = [rx as fn(f64) -> DMat3, ry, rz];
        let angles = [0.7, -0.4, 1.3];
        for i in 0..3 {
            for j in 0..3 {
                for k in 0..3 {
                    if i == j || j == k || i == k {
                        continue;
                    }
                    let q = euler_to_quat(&[i, j, k], &angles);
                    let m = mats[i](angles[0]) * mats[j](angles[1]) * mats[k](angles[2]);
                    assert!(close(DMat3::from_quat(q), m), "order {i}{j}{k}");
                    let back = quat_to_euler(q, &[i, j, k]);
                    for (a, b) in back.iter().zip(angles) {
                        assert!((a - b).abs() < 1e-9, "order {i}{j}{k}: {back:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn rotation_angle_is_accurate_for_tiny_steps() {
        let a = euler_to_quat(&[2, 0, 1], &[0.5, 0.2, -0.3]);
        let step = 1e-6;
        let b = a * axis_rotation(0, step);
        let got = rotation_angle(a, b);
        assert!((got - step).abs() < 1e-12, "{got}");
        // Double cover: q and -q are the same rotation.
        assert!(rotation_angle(a, -a) < 1e-12);
    }
}
