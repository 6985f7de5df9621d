//! BVH → VMC: families detected, rotations T-pose relative in Unity coordinates.

use glam::{Quat, Vec3};
use koma::bvh::retarget::{canonical, BoneMap, Retarget};
use koma::core::skeleton::Pose;

use crate::common::load;

#[test]
fn families_are_detected_across_the_corpus() {
    crate::need_corpus!();
    for (file, family) in [
        ("cmu_01_01.bvh", "cmu"),
        ("cmu_131_01.bvh", "cmu-3dsmax"),
        ("assimp_Boxing_Toes.bvh", "biovision"),
        ("bvhtoolbox_test_mocapbank.bvh", "biovision"),
        ("pymo_AV_8Walk_Meredith_HVHA_Rep1.bvh", "humanik"),
        ("bandai_dataset-1_kick_normal_001.bvh", "bandai"),
    ] {
        let m = load(file);
        let map = BoneMap::detect(&m.skeleton).unwrap();
        assert_eq!(map.family, family, "{file}");
        let rt = Retarget::new(&m.skeleton, &map).unwrap();
        let names: Vec<&str> = rt.names().collect();
        for must in [
            "Hips",
            "Spine",
            "Head",
            "LeftUpperArm",
            "RightLowerArm",
            "LeftHand",
            "LeftUpperLeg",
            "RightFoot",
        ] {
            assert!(
                names.contains(&must),
                "{file}: {must} missing from {names:?}"
            );
        }
        assert!(
            rt.unmapped.is_empty(),
            "{file}: unknown joints {:?}",
            rt.unmapped
        );
    }
}

/// World rotation of each sent bone, composing the local rotations down the Unity chain.
fn unity_world(names: &[&str], parents: &[Option<usize>], rot: &[Quat]) -> Vec<Quat> {
    let mut w: Vec<Quat> = Vec::with_capacity(names.len());
    for i in 0..names.len() {
        let q = match parents[i] {
            Some(p) => w[p] * rot[i],
            None => rot[i],
        };
        w.push(q);
    }
    w
}

#[test]
fn bones_point_where_the_capture_points_them_in_unity_space() {
    crate::need_corpus!();
    for file in [
        "cmu_131_01.bvh",
        "assimp_Boxing_Toes.bvh",
        "pymo_AV_8Walk_Meredith_HVHA_Rep1.bvh",
        "bandai_dataset-1_kick_normal_001.bvh",
    ] {
        let m = load(file);
        let sk = &m.skeleton;
        let map = BoneMap::detect(sk).unwrap();
        let rt = Retarget::new(sk, &map).unwrap();
        let names: Vec<&str> = rt.names().collect();
        // Unity parent of each sent bone, from the BVH hierarchy.
        let joint_of = |u: &str| {
            sk.joints
                .iter()
                .position(|j| map.bones.get(&j.name).is_some_and(|x| x == u))
                .unwrap()
        };
        let parents: Vec<Option<usize>> = names
            .iter()
            .map(|n| {
                let mut a = sk.joints[joint_of(n)].parent;
                while let Some(p) = a {
                    if let Some(k) = names
                        .iter()
                        .position(|x| map.bones.get(&sk.joints[p].name).is_some_and(|u| u == x))
                    {
                        return Some(k);
                    }
                    a = sk.joints[p].parent;
                }
                None
            })
            .collect();
        let (mut pos, mut rot) = (Vec::new(), Vec::new());
        let mut pose = Pose::default();
        let mut world = Vec::new();
        for f in [0, m.frames() / 3, m.frames() - 1] {
            sk.pose_into(m.frame(f), &mut pose);
            rt.convert(sk, &pose, &mut pos, &mut rot);
            for q in &rot {
                assert!((q.length() - 1.0).abs() < 1e-4 && q.is_finite());
            }
            let w = unity_world(&names, &parents, &rot);
            sk.world_positions(&pose, &mut world);
            // Each limb bone's T-pose direction, turned by its Unity world rotation, is the
            // captured bone direction (mirrored into Unity's left-handed frame).
            for (a, b) in [
                ("LeftUpperArm", "LeftLowerArm"),
                ("RightLowerArm", "RightHand"),
                ("LeftUpperLeg", "LeftLowerLeg"),
                ("RightLowerLeg", "RightFoot"),
            ] {
                let ia = names.iter().position(|n| *n == a).unwrap();
                let d = world[joint_of(b)] - world[joint_of(a)];
                let want = Vec3::new(-d.x as f32, d.y as f32, d.z as f32).normalize();
                let got = w[ia] * canonical(a).unwrap();
                let deg = want.dot(got).clamp(-1.0, 1.0).acos().to_degrees();
                assert!(deg < 5.0, "{file} frame {f} {a}: {deg:.1}° off");
            }
            assert!(pos[0].is_finite());
            // Issue 13, item 7: every bone carries its rest offset (it was (0,0,0) for all
            // but the hips, which collapses an avatar in a receiver that applies bone
            // positions). A receiver's forward kinematics from the sent local positions and
            // rotations puts each bone where the capture has it, in metres.
            let mut at = vec![Vec3::ZERO; names.len()];
            for i in 0..names.len() {
                at[i] = match parents[i] {
                    Some(p) => at[p] + w[p] * pos[i],
                    None => pos[i],
                };
            }
            // (A joint at its parent's place, as CMU's spine at the hips, is at (0,0,0).)
            let placed = pos.iter().skip(1).filter(|p| p.length() > 0.01).count();
            assert!(placed * 10 >= (names.len() - 1) * 8, "{file}: {pos:?}");
            let at_of = |u: &str| at[names.iter().position(|n| *n == u).unwrap()];
            for (a, b) in [
                ("Hips", "Spine"),
                ("LeftUpperArm", "LeftLowerArm"),
                ("RightLowerArm", "RightHand"),
                ("LeftUpperLeg", "LeftLowerLeg"),
                ("RightLowerLeg", "RightFoot"),
                ("LeftFoot", "LeftToes"),
            ] {
                if !names.contains(&b) {
                    continue;
                }
                let d = world[joint_of(b)] - world[joint_of(a)];
                if d.length() < 1e-6 {
                    continue;
                }
                let want = Vec3::new(-d.x as f32, d.y as f32, d.z as f32).normalize();
                let got = (at_of(b) - at_of(a)).normalize();
                let deg = want.dot(got).clamp(-1.0, 1.0).acos().to_degrees();
                assert!(deg < 5.0, "{file} frame {f} {a} → {b}: {deg:.1}° off");
            }
            // The scale is 0.85 m of leg.
            let leg = (at_of("LeftLowerLeg") - at_of("LeftUpperLeg")).length()
                + (at_of("LeftFoot") - at_of("LeftLowerLeg")).length();
            assert!((leg - 0.85).abs() < 1e-3, "{file}: leg {leg} m");
        }
    }
}

#[test]
fn standing_capture_is_upright_with_its_left_at_minus_x() {
    let m = load("cmu_131_01.bvh");
    let sk = &m.skeleton;
    let map = BoneMap::detect(sk).unwrap();
    let rt = Retarget::new(sk, &map).unwrap();
    let (mut pos, mut rot) = (Vec::new(), Vec::new());
    rt.convert(sk, &sk.pose(m.frame(0)), &mut pos, &mut rot);
    let hips = rot[0];
    let up = hips * Vec3::Y;
    assert!(up.y > 0.9, "hips up {up}");
    // Hips about a metre up (scaled from the leg length), not centimetres or inches.
    assert!((0.6..1.3).contains(&pos[0].y), "hips at {}", pos[0]);
}
