//! The body an extreme is read on: its limb points found by name ([`limb_points`]: head,
//! hands, elbows, knees and feet, in several naming conventions, else every joint), the body's
//! height that is the unit ([`body_height`]), and the points' path ([`PathSolver`]): positions
//! relative to the pelvis in the body's heading frame, in body heights.

use glam::{DQuat, DVec3};

use crate::core::skeleton::{Pose, Skeleton};
use crate::core::stops::reference_joint;

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum BodySide {
    Left,
    Right,
}

fn side_of(name: &str) -> Option<BodySide> {
    let lower = name.to_ascii_lowercase();
    if lower.contains("left") {
        return Some(BodySide::Left);
    }
    if lower.contains("right") {
        return Some(BodySide::Right);
    }
    let b = name.as_bytes();
    let tagged = |c: u8| {
        let up = c.to_ascii_uppercase();
        // `Hand_L`, `hand.l`, `L_Hand`, `LHand` (an upper-case letter after the L).
        lower.ends_with(&format!("_{}", (up as char).to_ascii_lowercase()))
            || lower.ends_with(&format!(".{}", (up as char).to_ascii_lowercase()))
            || lower.starts_with(&format!("{}_", (up as char).to_ascii_lowercase()))
            || (b.len() > 1 && b[0] == up && b[1].is_ascii_uppercase())
    };
    if tagged(b'L') {
        Some(BodySide::Left)
    } else if tagged(b'R') {
        Some(BodySide::Right)
    } else {
        None
    }
}

/// What a joint's name says it is: 0 head, 1 hand, 2 elbow, 3 knee, 4 foot.
fn kind_of(name: &str) -> Option<usize> {
    let n = name.to_ascii_lowercase();
    let has = |w: &str| n.contains(w);
    if has("end") || has("site") || has("toe") || has("finger") || has("thumb") || has("index") {
        return None;
    }
    if has("head") {
        Some(0)
    } else if has("hand") || has("wrist") {
        Some(1)
    } else if has("forearm") || has("lowerarm") || has("lowarm") || has("elbow") {
        Some(2)
    } else if has("knee")
        || has("lowerleg")
        || has("lowleg")
        || has("shin")
        || has("calf")
        || (has("leg") && !has("up") && !has("thigh"))
    {
        Some(3)
    } else if has("foot") || has("ankle") {
        Some(4)
    } else {
        None
    }
}

fn depth(sk: &Skeleton, mut j: usize) -> usize {
    let mut d = 0;
    while let Some(p) = sk.joints[j].parent {
        d += 1;
        j = p;
        if d > sk.joints.len() {
            break;
        }
    }
    d
}

/// The limb points of a skeleton: its head, hands, elbows, knees and feet (up to nine), by
/// their names (`Head`; `LeftHand`, `Hand_L`, `LWrist`; `LeftForeArm`, `LowerArm_L`;
/// `LeftLeg`, `LowerLeg_L`, `LKnee`; `LeftFoot`, `Foot_L`; the joint nearest the root where
/// several match). A skeleton where fewer than five are found uses every joint but the
/// reference.
pub fn limb_points(sk: &Skeleton) -> Vec<usize> {
    let mut best: [Option<usize>; 9] = [None; 9];
    for (i, j) in sk.joints.iter().enumerate() {
        let Some(kind) = kind_of(&j.name) else {
            continue;
        };
        let slot = match (kind, side_of(&j.name)) {
            (0, _) => 0,
            (k, Some(BodySide::Left)) => 2 * k - 1,
            (k, Some(BodySide::Right)) => 2 * k,
            _ => continue,
        };
        if best[slot].is_none_or(|b| depth(sk, i) < depth(sk, b)) {
            best[slot] = Some(i);
        }
    }
    let mut found: Vec<usize> = best.iter().flatten().copied().collect();
    if found.len() < 5 {
        let r = reference_joint(sk);
        found = (0..sk.joints.len()).filter(|&j| j != r).collect();
    }
    found.sort_unstable();
    found
}

/// Length of the bone chain between joint `a` and its ancestor-or-relative `b` at rest.
fn chain_length(sk: &Skeleton, a: usize, b: usize) -> f64 {
    let up = |mut j: usize| {
        let mut v = vec![(j, 0.0)];
        let mut len = 0.0;
        while let Some(p) = sk.joints[j].parent {
            len += sk.joints[j].offset.length();
            j = p;
            v.push((j, len));
            if v.len() > sk.joints.len() + 1 {
                break;
            }
        }
        v
    };
    let (ua, ub) = (up(a), up(b));
    for &(ja, la) in &ua {
        if let Some(&(_, lb)) = ub.iter().find(|x| x.0 == ja) {
            return la + lb;
        }
    }
    0.0
}

/// The body's height for the extremes' unit: head to pelvis plus pelvis to foot along the
/// bones at rest (whatever the rest pose's orientation); without both, twice the longest
/// chain from the pelvis to a limb point.
pub fn body_height(sk: &Skeleton, points: &[usize]) -> f64 {
    let r = reference_joint(sk);
    let named = |kind: usize| {
        points
            .iter()
            .copied()
            .find(|&j| kind_of(&sk.joints[j].name) == Some(kind))
    };
    let h = match (named(0), named(4)) {
        (Some(head), Some(foot)) => chain_length(sk, head, r) + chain_length(sk, foot, r),
        _ => {
            2.0 * points
                .iter()
                .map(|&p| chain_length(sk, p, r))
                .fold(0.0, f64::max)
        }
    };
    if h > 1e-9 {
        h
    } else {
        sk.rest_extent().max(1e-9)
    }
}

/// Limb points' positions relative to the pelvis, in the body's heading frame, in body
/// heights. The up axis is the world's Y, unless the first pose has the head (or the limb
/// points' mean) further from the pelvis along Z (a Z-up file).
#[derive(Debug, Clone)]
pub struct PathSolver {
    reference: usize,
    points: Vec<usize>,
    inv_height: f64,
    up: Option<DVec3>,
    world: Vec<DVec3>,
    world_rot: Vec<DQuat>,
}

impl PathSolver {
    pub fn new(sk: &Skeleton) -> PathSolver {
        let points = limb_points(sk);
        PathSolver {
            reference: reference_joint(sk),
            inv_height: 1.0 / body_height(sk, &points),
            points,
            up: None,
            world: Vec::with_capacity(sk.joints.len()),
            world_rot: Vec::with_capacity(sk.joints.len()),
        }
    }

    pub fn points(&self) -> &[usize] {
        &self.points
    }

    /// Fills `out` (one position per limb point) from `pose`.
    pub fn path(&mut self, sk: &Skeleton, pose: &Pose, out: &mut Vec<DVec3>) {
        let (mut world, mut rot) = (
            std::mem::take(&mut self.world),
            std::mem::take(&mut self.world_rot),
        );
        sk.world_transforms(pose, &mut world, &mut rot);
        self.path_from(sk, &world, &rot, out);
        (self.world, self.world_rot) = (world, rot);
    }

    /// [`PathSolver::path`] from the pose's world transforms, already computed
    /// ([`Skeleton::world_transforms`]).
    pub fn path_from(
        &mut self,
        sk: &Skeleton,
        world: &[DVec3],
        world_rot: &[DQuat],
        out: &mut Vec<DVec3>,
    ) {
        let (p0, q0) = (world[self.reference], world_rot[self.reference]);
        let up = *self.up.get_or_insert_with(|| {
            let head = self
                .points
                .iter()
                .find(|&&j| kind_of(&sk.joints[j].name) == Some(0));
            let d = match head {
                Some(&h) => world[h] - p0,
                None => self.points.iter().map(|&j| world[j] - p0).sum(),
            };
            if d.z.abs() > d.y.abs() && d.z.abs() > d.x.abs() {
                DVec3::new(0.0, 0.0, d.z.signum())
            } else {
                DVec3::Y
            }
        });
        // The heading: the pelvis's forward (its local axis most across `up`) turned about up.
        let across = if up.z != 0.0 { DVec3::X } else { DVec3::Z };
        let f = q0 * across;
        let flat = f - up * f.dot(up);
        let heading = if flat.length_squared() > 1e-12 {
            let a = across.cross(flat).dot(up).atan2(across.dot(flat));
            DQuat::from_axis_angle(up, a)
        } else {
            DQuat::IDENTITY
        };
        let inv = heading.conjugate();
        out.clear();
        out.extend(
            self.points
                .iter()
                .map(|&j| inv * (world[j] - p0) * self.inv_height),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limb_points_by_name_on_three_conventions() {
        let m = crate::testing::cmu_take();
        let sk = &m.skeleton;
        let names: Vec<&str> = limb_points(sk)
            .iter()
            .map(|&j| sk.joints[j].name.as_str())
            .collect();
        // CMU's 131 naming: wrists, elbows, knees and ankles (not `lhand`, a hand's child).
        for want in [
            "Head",
            "LeftWrist",
            "RightWrist",
            "LeftElbow",
            "RightElbow",
            "LeftKnee",
            "RightKnee",
            "LeftAnkle",
            "RightAnkle",
        ] {
            assert!(names.contains(&want), "{want} not in {names:?}");
        }
        assert_eq!(names.len(), 9, "{names:?}");
        for (n, s, k) in [
            ("Hand_L", Some(BodySide::Left), Some(1)),
            ("LowerLeg_R", Some(BodySide::Right), Some(3)),
            ("LWrist", Some(BodySide::Left), Some(1)),
            ("RKnee", Some(BodySide::Right), Some(3)),
            ("LeftUpLeg", Some(BodySide::Left), None),
            ("LeftHandIndex1", Some(BodySide::Left), None),
            ("Head", None, Some(0)),
        ] {
            assert_eq!((side_of(n), kind_of(n)), (s, k), "{n}");
        }
    }
}
