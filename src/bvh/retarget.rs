//! BVH → VMC: joint names to Unity HumanBodyBones, BVH coordinates to Unity's, and rotations
//! made relative to a T-pose rest, as VMC receivers expect (zero rotation = T-pose).
//!
//! Owns: bone maps (`config/bonemaps/*.toml`, embedded; a family is detected from the joint
//! names, or given with `--bonemap`), the rest alignment, and per-frame conversion.
//!
//! Method, per frame: forward kinematics gives each joint's world rotation G in the file's
//! frame; a mirror of X turns the right-handed BVH frame into Unity's left-handed one; each
//! mapped bone has a rest correction C that turns its rest direction (joint → mapped child,
//! from the OFFSETs) into the Unity T-pose direction (spine up, arms out to ±X, legs down,
//! toes forward), and for the hips also the body's left–right axis, so T-space world rotation
//! is R = G·C⁻¹ and the local rotation sent is R_parent⁻¹·R (parent = nearest mapped
//! ancestor). Positions are scaled to metres from the leg length (0.85 m).
//!
//! What is lost: unmapped joints (fingers, extra spine or neck links, CMU's zero-length hip
//! joints) are not sent — their rotations still reach the mapped bones below them; twist
//! about each limb's own axis follows the rest pose's shortest-arc alignment, so a limb whose
//! rest twist differs from Unity's keeps that constant offset; bone lengths are the
//! receiver's, not the capture's; only the hips carry position.

use std::collections::BTreeMap;

use glam::{DQuat, DVec3, Quat, Vec3};
use serde::Deserialize;
use thiserror::Error;

use crate::core::skeleton::{Pose, Skeleton};

/// The shipped bone maps.
pub const BONEMAPS: &[(&str, &str)] = &[
    ("cmu", include_str!("../../config/bonemaps/cmu.toml")),
    (
        "cmu-3dsmax",
        include_str!("../../config/bonemaps/cmu-3dsmax.toml"),
    ),
    (
        "biovision",
        include_str!("../../config/bonemaps/biovision.toml"),
    ),
    (
        "humanik",
        include_str!("../../config/bonemaps/humanik.toml"),
    ),
    ("bandai", include_str!("../../config/bonemaps/bandai.toml")),
    ("mixamo", include_str!("../../config/bonemaps/mixamo.toml")),
];

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoneMap {
    pub family: String,
    /// BVH joint name → Unity bone name ("" = known, not sent).
    pub bones: BTreeMap<String, String>,
}

/// Why a bone map or a retarget could not be made.
#[derive(Debug, Error)]
pub enum RetargetError {
    #[error("{origin}")]
    Toml {
        origin: String,
        #[source]
        source: toml::de::Error,
    },
    #[error("{origin}: bones.{key}: unknown Unity bone {bone:?}")]
    UnknownBone {
        origin: String,
        key: String,
        bone: String,
    },
    #[error("no bone map fits this skeleton (best: {best} knows {known} of {joints} joints); give one with --bonemap (shipped: {shipped})")]
    NoMapFits {
        best: String,
        known: usize,
        joints: usize,
        shipped: String,
    },
    #[error("the bone map gives no Hips for this skeleton")]
    NoHips,
}

impl BoneMap {
    pub fn parse(text: &str, origin: &str) -> Result<BoneMap, RetargetError> {
        let m: BoneMap = toml::from_str(text).map_err(|source| RetargetError::Toml {
            origin: origin.to_string(),
            source,
        })?;
        for (k, v) in &m.bones {
            if !v.is_empty() && canonical(v).is_none() {
                return Err(RetargetError::UnknownBone {
                    origin: origin.to_string(),
                    key: k.clone(),
                    bone: v.clone(),
                });
            }
        }
        Ok(m)
    }

    pub fn shipped() -> Vec<BoneMap> {
        BONEMAPS
            .iter()
            .map(|(n, t)| BoneMap::parse(t, n).expect("shipped bone maps are valid"))
            .collect()
    }

    /// The shipped map of this name (`cmu`, `mixamo`, …; as listed in [`BONEMAPS`]).
    pub fn named(name: &str) -> Option<BoneMap> {
        BONEMAPS
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(n, t)| BoneMap::parse(t, n).expect("shipped bone maps are valid"))
    }

    /// The names of the shipped maps, comma-separated.
    pub fn shipped_names() -> String {
        BONEMAPS
            .iter()
            .map(|(n, _)| *n)
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// How many of the skeleton's joints this map knows.
    pub fn score(&self, sk: &Skeleton) -> usize {
        sk.joints
            .iter()
            .filter(|j| self.bones.contains_key(&j.name))
            .count()
    }

    /// The shipped map that knows most of the skeleton's joints (at least half of them).
    pub fn detect(sk: &Skeleton) -> Result<BoneMap, RetargetError> {
        let maps = Self::shipped();
        let best = maps
            .into_iter()
            .max_by_key(|m| m.score(sk))
            .expect("maps exist");
        let s = best.score(sk);
        if s * 2 < sk.joints.len() || s < 5 {
            return Err(RetargetError::NoMapFits {
                best: best.family,
                known: s,
                joints: sk.joints.len(),
                shipped: Self::shipped_names(),
            });
        }
        Ok(best)
    }
}

/// Unity T-pose direction of a bone (toward its child), in Unity coordinates: the avatar faces
/// +Z, its left is −X, up is +Y.
pub fn canonical(bone: &str) -> Option<Vec3> {
    let left = bone.starts_with("Left");
    let side = if left { -1.0 } else { 1.0 };
    let b = bone.trim_start_matches("Left").trim_start_matches("Right");
    Some(match b {
        "Hips" | "Spine" | "Chest" | "UpperChest" | "Neck" | "Head" => Vec3::Y,
        "Shoulder" | "UpperArm" | "LowerArm" | "Hand" => Vec3::X * side,
        "UpperLeg" | "LowerLeg" => -Vec3::Y,
        "Foot" | "Toes" => Vec3::Z,
        _ => return None,
    })
}

/// Reflects X: a right-handed rotation as the left-handed one it looks like.
fn mirror_q(q: DQuat) -> DQuat {
    DQuat::from_xyzw(q.x, -q.y, -q.z, q.w)
}

fn mirror_v(v: DVec3) -> DVec3 {
    DVec3::new(-v.x, v.y, v.z)
}

/// A prepared conversion for one skeleton.
pub struct Retarget {
    /// Mapped joints in skeleton order: (joint, Unity name, nearest mapped ancestor index
    /// into this list, rest correction C).
    bones: Vec<(usize, String, Option<usize>, DQuat)>,
    /// Joints the map does not name (unknown to it).
    pub unmapped: Vec<String>,
    /// Every joint not sent, in skeleton order: those the map does not name, those it maps
    /// to "" (known, not sent: fingers, zero-length links) and a second joint for a bone
    /// already taken.
    pub not_sent: Vec<String>,
    pub family: String,
    scale: f64,
    hips: usize,
    /// Per mapped bone, its local position in the T-pose (metres, Unity axes): the rest
    /// offset from its nearest mapped ancestor, turned as that ancestor's rest correction
    /// turns it (so it lies along the T-pose directions the rotations are relative to).
    rest_local: Vec<Vec3>,
}

impl Retarget {
    pub fn new(sk: &Skeleton, map: &BoneMap) -> Result<Retarget, RetargetError> {
        // Rest world positions from the OFFSETs (position channels replace them only in
        // frames; the OFFSETs are the rest geometry).
        let mut rest = vec![DVec3::ZERO; sk.joints.len()];
        for (i, j) in sk.joints.iter().enumerate() {
            rest[i] = j.parent.map_or(DVec3::ZERO, |p| rest[p] + j.offset);
        }
        let name_of = |i: usize| {
            map.bones
                .get(&sk.joints[i].name)
                .filter(|v| !v.is_empty())
                .cloned()
        };
        let mut bones: Vec<(usize, String, Option<usize>, DQuat)> = Vec::new();
        let mut unmapped = Vec::new();
        let mut not_sent = Vec::new();
        let mut slot = vec![None; sk.joints.len()];
        for (i, j) in sk.joints.iter().enumerate() {
            let Some(unity) = name_of(i) else {
                if !map.bones.contains_key(&j.name) {
                    unmapped.push(j.name.clone());
                }
                not_sent.push(j.name.clone());
                continue;
            };
            if bones.iter().any(|b| b.1 == unity) {
                // Two joints for one bone: keep the first (nearer the root).
                not_sent.push(j.name.clone());
                continue;
            }
            let mut a = j.parent;
            while let Some(p) = a {
                if slot[p].is_some() {
                    break;
                }
                a = sk.joints[p].parent;
            }
            slot[i] = Some(bones.len());
            bones.push((i, unity, a.and_then(|p| slot[p]), DQuat::IDENTITY));
        }
        // Unity requires a Spine; a rig whose first link above the hips is a chest (as
        // mocapbank's Hips → Chest → Chest2) has its chain moved down one.
        if !bones.iter().any(|b| b.1 == "Spine") && bones.iter().any(|b| b.1 == "Chest") {
            for b in bones.iter_mut() {
                b.1 = match b.1.as_str() {
                    "Chest" => "Spine".into(),
                    "UpperChest" => "Chest".into(),
                    other => other.into(),
                };
            }
        }
        let Some(hips_slot) = bones.iter().position(|b| b.1 == "Hips") else {
            return Err(RetargetError::NoHips);
        };
        // Rest corrections: rest direction (to the nearest mapped descendant, else the first
        // child or end site) → T-pose direction.
        let first_mapped_child = |i: usize| -> Option<usize> {
            let mut stack: Vec<usize> = (0..sk.joints.len())
                .filter(|&c| sk.joints[c].parent == Some(i))
                .collect();
            while let Some(c) = stack.first().copied() {
                stack.remove(0);
                if slot[c].is_some() {
                    return Some(c);
                }
                stack.extend((0..sk.joints.len()).filter(|&g| sk.joints[g].parent == Some(c)));
            }
            None
        };
        for b in bones.iter_mut() {
            let (i, unity) = (b.0, b.1.clone());
            let target = canonical(&unity).expect("validated").as_dvec3();
            let dir = if unity == "Hips" {
                // The hips point to the spine.
                bones_dir_to(sk, &rest, i, |c| {
                    map.bones
                        .get(&sk.joints[c].name)
                        .is_some_and(|u| u == "Spine" || u == "Chest")
                })
            } else {
                first_mapped_child(i)
                    .map(|c| rest[c] - rest[i])
                    .or_else(|| sk.joints[i].end_site)
                    .or_else(|| {
                        (0..sk.joints.len())
                            .find(|&c| sk.joints[c].parent == Some(i))
                            .map(|c| sk.joints[c].offset)
                    })
            };
            let dir = dir.map(mirror_v).filter(|d| d.length() > 1e-9);
            b.3 = match dir {
                Some(d) => DQuat::from_rotation_arc(d.normalize(), target),
                None => DQuat::IDENTITY,
            };
        }
        // The hips also fix the body's facing: its left–right axis from the upper legs.
        let find = |bones: &[(usize, String, Option<usize>, DQuat)], u: &str| {
            bones.iter().find(|b| b.1 == u).map(|b| b.0)
        };
        if let (Some(l), Some(r)) = (find(&bones, "LeftUpperLeg"), find(&bones, "RightUpperLeg")) {
            let c = bones[hips_slot].3;
            let lr = c * mirror_v(rest[l] - rest[r]);
            // After C the spine is up; turn about Y so that right → left points to −X.
            let flat = DVec3::new(lr.x, 0.0, lr.z);
            if flat.length() > 1e-9 {
                let yaw = DQuat::from_rotation_arc(flat.normalize(), -DVec3::X);
                bones[hips_slot].3 = yaw * c;
            }
        }
        let leg = |u: &str, v: &str| match (find(&bones, u), find(&bones, v)) {
            (Some(a), Some(b)) => (rest[b] - rest[a]).length(),
            _ => 0.0,
        };
        let leg_len = leg("LeftUpperLeg", "LeftLowerLeg") + leg("LeftLowerLeg", "LeftFoot");
        let scale = if leg_len > 1e-9 { 0.85 / leg_len } else { 0.01 };
        // A receiver that applies bone positions (EVMC4U's BonePositionSynchronize, on by
        // default) sets each bone's local position: the T-pose offset from its parent bone,
        // whose rest rotation is the identity (a normalised humanoid), so in Unity's axes.
        let rest_local = bones
            .iter()
            .map(|b| match b.2 {
                Some(p) => {
                    let (pj, c) = (bones[p].0, bones[p].3);
                    (c * mirror_v(rest[b.0] - rest[pj]) * scale).as_vec3()
                }
                None => Vec3::ZERO,
            })
            .collect();
        Ok(Retarget {
            rest_local,
            hips: bones[hips_slot].0,
            bones,
            unmapped,
            not_sent,
            family: map.family.clone(),
            scale,
        })
    }

    /// Unity bone names in send order (Hips first).
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.bones.iter().map(|b| b.1.as_str())
    }

    /// Converts one pose: per mapped bone its local position (the hips: where they are,
    /// in metres; the others: their T-pose offset from the parent bone, in metres) and its
    /// local rotation.
    pub fn convert(
        &self,
        sk: &Skeleton,
        pose: &Pose,
        pos_out: &mut Vec<Vec3>,
        rot_out: &mut Vec<Quat>,
    ) {
        // World rotations and positions.
        let n = sk.joints.len();
        let mut world_r = vec![DQuat::IDENTITY; n];
        let mut world_p = vec![DVec3::ZERO; n];
        for (i, j) in sk.joints.iter().enumerate() {
            match j.parent {
                Some(p) => {
                    world_p[i] = world_p[p] + world_r[p] * pose.translations[i];
                    world_r[i] = world_r[p] * pose.rotations[i];
                }
                None => {
                    world_p[i] = pose.translations[i];
                    world_r[i] = pose.rotations[i];
                }
            }
        }
        let t_space: Vec<DQuat> = self
            .bones
            .iter()
            .map(|b| (mirror_q(world_r[b.0]) * b.3.conjugate()).normalize())
            .collect();
        pos_out.clear();
        rot_out.clear();
        for (k, b) in self.bones.iter().enumerate() {
            let local = match b.2 {
                Some(p) => t_space[p].conjugate() * t_space[k],
                None => t_space[k],
            };
            let local = local.normalize();
            rot_out.push(local.as_quat());
            pos_out.push(if b.0 == self.hips {
                (mirror_v(world_p[b.0]) * self.scale).as_vec3()
            } else {
                self.rest_local[k]
            });
        }
    }
}

fn bones_dir_to(
    sk: &Skeleton,
    rest: &[DVec3],
    i: usize,
    is_target: impl Fn(usize) -> bool,
) -> Option<DVec3> {
    (0..sk.joints.len())
        .find(|&c| is_target(c) && is_descendant(sk, c, i))
        .map(|c| rest[c] - rest[i])
}

fn is_descendant(sk: &Skeleton, c: usize, of: usize) -> bool {
    let mut a = sk.joints[c].parent;
    while let Some(p) = a {
        if p == of {
            return true;
        }
        a = sk.joints[p].parent;
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_maps_parse() {
        assert_eq!(BoneMap::shipped().len(), 6);
        assert_eq!(BoneMap::named("mixamo").unwrap().family, "mixamo");
        assert_eq!(canonical("LeftUpperArm"), Some(-Vec3::X));
        assert_eq!(canonical("RightHand"), Some(Vec3::X));
        assert_eq!(canonical("Tail"), None);
    }
}
