//! The input's choice of a VMC stream's hierarchy: Unity's for HumanBodyBones names, an
//! input's `skeleton` file, its `bones` map; the flat skeleton otherwise.

use super::*;

/// A VMC stream of HumanBodyBones names gets Unity's hierarchy whatever order its bones
/// arrive in: parents before children, each bone under its nearest present ancestor, the
/// first frame's local positions as offsets — so the shape view runs on it (a stream of
/// other names keeps the flat skeleton).
#[test]
fn a_humanoid_vmc_stream_gets_the_humanoid_hierarchy() {
    use crate::bvh::retarget::{BoneMap, Retarget};
    let m = crate::testing::cmu_take();
    let rt = Retarget::new(&m.skeleton, &BoneMap::detect(&m.skeleton).unwrap()).unwrap();
    // Sent children first: the bones in reverse of the hierarchy's order.
    let bones: Vec<String> = rt.names().map(str::to_string).collect();
    let sent: Vec<usize> = (0..bones.len()).rev().collect();
    let names: Vec<String> = std::iter::once("root".to_string())
        .chain(sent.iter().map(|&i| bones[i].clone()))
        .collect();
    let mut t = task("");
    let t0 = Instant::now();
    let a = addr(4100);
    let mut pose = crate::core::skeleton::Pose::default();
    let mut first_pos = Vec::new();
    for f in 0..60 {
        m.skeleton.pose_into(m.frame(f), &mut pose);
        let (mut pos, mut rot) = (Vec::new(), Vec::new());
        rt.convert(&m.skeleton, &pose, &mut pos, &mut rot);
        let pos: Vec<glam::Vec3> = std::iter::once(glam::Vec3::ZERO)
            .chain(sent.iter().map(|&i| pos[i]))
            .collect();
        let rot: Vec<glam::Quat> = std::iter::once(glam::Quat::IDENTITY)
            .chain(sent.iter().map(|&i| rot[i]))
            .collect();
        if f == 0 {
            first_pos = pos.clone();
        }
        let mut enc = crate::protocol::vmc::Encoder::default();
        let mut out = Vec::new();
        enc.encode(&names, &pos, &rot, f as f32 / 120.0, 65000, &mut |d| {
            out.push(Bytes::from(d.to_vec()))
        });
        for d in out {
            t.datagram(d, a, t0 + Duration::from_micros(8333 * f as u64));
        }
    }
    let s = &t.streams[&t.vmc_ids[&a].id];
    assert!(s.core.is_some());
    let sk = &s.skeleton;
    let idx = |n: &str| sk.find(n).unwrap_or_else(|| panic!("{n} missing"));
    let parent = |n: &str| sk.joints[idx(n)].parent.map(|p| sk.joints[p].name.as_str());
    assert_eq!(sk.joints[0].parent, None);
    assert_eq!(parent("Hips"), Some(sk.joints[0].name.as_str()));
    assert_eq!(parent("Spine"), Some("Hips"));
    assert_eq!(parent("LeftLowerArm"), Some("LeftUpperArm"));
    assert_eq!(parent("LeftHand"), Some("LeftLowerArm"));
    assert_eq!(parent("RightFoot"), Some("RightLowerLeg"));
    assert_eq!(parent("Head"), Some("Neck"));
    for (i, j) in sk.joints.iter().enumerate().skip(1) {
        assert!(
            j.parent.is_some_and(|p| p < i),
            "{} before its parent",
            j.name
        );
        // Offsets: the first frame's local position of that bone, whatever order it came in.
        let sent_at = names.iter().position(|n| *n == j.name).unwrap();
        let p = first_pos[sent_at];
        assert!(
            (j.offset - glam::DVec3::new(p.x as f64, p.y as f64, p.z as f64)).length() < 1e-6,
            "{}",
            j.name
        );
    }
    assert!(crate::core::stops::has_shape(sk));
    // The joints in the order a BVH hierarchy is written and read in: a recording's joints
    // (and the values written for them) are the stream's.
    let motion = crate::bvh::Motion {
        skeleton: sk.bvh_layout(),
        values: vec![0.0; sk.bvh_layout().channel_count()],
        frame_time: 1.0 / 120.0,
        ..crate::testing::cmu_take()
    };
    let mut text = Vec::new();
    crate::bvh::write(&mut text, &motion, Default::default()).unwrap();
    let back = crate::bvh::parse(std::str::from_utf8(&text).unwrap(), "rec.bvh").unwrap();
    let shape = |k: &crate::core::skeleton::Skeleton| -> Vec<(String, Option<usize>)> {
        k.joints
            .iter()
            .map(|j| (j.name.clone(), j.parent))
            .collect()
    };
    assert_eq!(shape(&back.skeleton), shape(sk));
    // Other names: the flat skeleton, as before.
    assert!(crate::protocol::vmc::humanoid(&["root".into(), "Bone1".into()], None).is_none());
}

/// Issue 32: a VMC stream whose bone names are not HumanBodyBones gets the hierarchy its
/// input names (`skeleton = "file.bvh"`): a CMU take's bones, sent flat with their local
/// positions, come out with the file's parents (the shape view on), in the file's order;
/// without the setting only the few Unity names among them find their place.
#[test]
fn an_input_naming_a_skeleton_gives_its_streams_that_hierarchy() {
    let m = crate::testing::cmu_take();
    let names: Vec<String> = std::iter::once("root".to_string())
        .chain(m.skeleton.joints.iter().map(|j| j.name.clone()))
        .collect();
    let datagrams = |f: usize| -> Vec<Bytes> {
        let mut pose = crate::core::skeleton::Pose::default();
        m.skeleton.pose_into(m.frame(f), &mut pose);
        let v3 = |d: glam::DVec3| glam::Vec3::new(d.x as f32, d.y as f32, d.z as f32);
        let q4 =
            |q: glam::DQuat| glam::Quat::from_xyzw(q.x as f32, q.y as f32, q.z as f32, q.w as f32);
        let pos: Vec<glam::Vec3> = std::iter::once(glam::Vec3::ZERO)
            .chain(pose.translations.iter().map(|&t| v3(t)))
            .collect();
        let rot: Vec<glam::Quat> = std::iter::once(glam::Quat::IDENTITY)
            .chain(pose.rotations.iter().map(|&q| q4(q)))
            .collect();
        let mut out = Vec::new();
        crate::protocol::vmc::Encoder::default().encode(&names, &pos, &rot, 0.0, 65000, &mut |d| {
            out.push(Bytes::from(d.to_vec()))
        });
        out
    };
    for named in [true, false] {
        let mut cfg = Config::from_toml(if named {
            "[[inputs]]\ntype = \"vmc\"\nskeleton = \"tests/data/cmu_131_01.bvh\"\n"
        } else {
            "[[inputs]]\ntype = \"vmc\"\n"
        })
        .unwrap();
        cfg.inputs[0]
            .load_skeleton(
                std::path::Path::new(env!("CARGO_MANIFEST_DIR")),
                "inputs[0]",
            )
            .unwrap();
        let mut t = task_of(&cfg);
        let t0 = Instant::now();
        let a = addr(4400);
        for f in 0..60 {
            for d in datagrams(f) {
                t.datagram(d, a, t0 + Duration::from_micros(8333 * f as u64));
            }
        }
        let s = &t.streams[&t.vmc_ids[&a].id];
        let sk = &s.skeleton;
        assert_eq!(sk.joints.len(), m.skeleton.joints.len() + 1);
        let as_file = m
            .skeleton
            .joints
            .iter()
            .filter(|j| {
                let got = sk.find(&j.name).unwrap();
                // (The file's root goes under the stream's root object.)
                let want = j.parent.map_or(sk.joints[0].name.as_str(), |p| {
                    m.skeleton.joints[p].name.as_str()
                });
                sk.joints[got].parent.map(|q| sk.joints[q].name.as_str()) == Some(want)
            })
            .count();
        if !named {
            // (Its `Hips` makes it humanoid: the CMU bones Unity does not name, `LeftKnee`
            // and the rest, go under the root.)
            assert!(
                as_file < m.skeleton.joints.len() / 2,
                "{as_file} joints as the file has them"
            );
            continue;
        }
        assert_eq!(as_file, m.skeleton.joints.len());
        assert!(crate::core::stops::has_shape(sk));
        // Every joint under the file's parent (the file's root under the stream's root), in
        // the file's order, with the first frame's local position as its offset.
        for (i, j) in m.skeleton.joints.iter().enumerate() {
            let got = &sk.joints[i + 1];
            assert_eq!(got.name, j.name);
            let want = j.parent.map_or(0, |p| p + 1);
            assert_eq!(got.parent, Some(want), "{}", j.name);
        }
        assert!(s.core.is_some());
    }
    // A koma input takes none (its streams carry their hierarchy), and a missing file is an
    // error naming the key.
    let e = Config::from_toml("[[inputs]]\ntype = \"koma\"\nskeleton = \"x.bvh\"\n").unwrap_err();
    assert!(
        e.0[0].contains("inputs[0].skeleton: a koma input's streams carry"),
        "{:?}",
        e.0
    );
    let mut c = Config::from_toml("[[inputs]]\ntype = \"vmc\"\nskeleton = \"nope.bvh\"\n").unwrap();
    let err = c.inputs[0]
        .load_skeleton(std::path::Path::new("/nonexistent"), "inputs[0]")
        .unwrap_err()
        .to_string();
    assert!(
        err.starts_with("inputs[0].skeleton: ") && err.contains("nope.bvh"),
        "{err}"
    );
}

/// Issue 32: a sender with names of its own (here every HumanBodyBones name with a rig's
/// prefix, as a Mixamo rig sends `mixamorig:Hips`) is flat; with the input's `bones`
/// table renaming them to HumanBodyBones it gets the humanoid hierarchy under those names,
/// the shape view on. A bad table is an error naming the key: a name that is not a
/// HumanBodyBones one (with the near one), two bones renamed alike, a koma input.
#[test]
fn an_inputs_bone_map_renames_a_senders_bones_into_the_humanoid_hierarchy() {
    use crate::bvh::retarget::{BoneMap, Retarget};
    let m = crate::testing::cmu_take();
    let rt = Retarget::new(&m.skeleton, &BoneMap::detect(&m.skeleton).unwrap()).unwrap();
    let unity: Vec<String> = rt.names().map(str::to_string).collect();
    let names: Vec<String> = std::iter::once("root".to_string())
        .chain(unity.iter().map(|n| format!("rig:{n}")))
        .collect();
    let table: String = unity
        .iter()
        .map(|n| format!("\"rig:{n}\" = \"{n}\"\n"))
        .collect();
    for mapped in [false, true] {
        let toml = if mapped {
            format!("[[inputs]]\ntype = \"vmc\"\n[inputs.bones]\n{table}")
        } else {
            "[[inputs]]\ntype = \"vmc\"\n".to_string()
        };
        let cfg = Config::from_toml(&toml).unwrap();
        let mut t = task_of(&cfg);
        let t0 = Instant::now();
        let a = addr(4500);
        let mut pose = crate::core::skeleton::Pose::default();
        for f in 0..60 {
            m.skeleton.pose_into(m.frame(f), &mut pose);
            let (mut pos, mut rot) = (Vec::new(), Vec::new());
            rt.convert(&m.skeleton, &pose, &mut pos, &mut rot);
            pos.insert(0, glam::Vec3::ZERO);
            rot.insert(0, glam::Quat::IDENTITY);
            let mut out = Vec::new();
            crate::protocol::vmc::Encoder::default().encode(
                &names,
                &pos,
                &rot,
                f as f32 / 120.0,
                65000,
                &mut |d| out.push(Bytes::from(d.to_vec())),
            );
            for d in out {
                t.datagram(d, a, t0 + Duration::from_micros(8333 * f as u64));
            }
        }
        let s = &t.streams[&t.vmc_ids[&a].id];
        assert!(s.core.is_some());
        let sk = &s.skeleton;
        assert_eq!(sk.joints.len(), names.len());
        if !mapped {
            assert!(sk.find("rig:Hips").is_some());
            assert!(!crate::core::stops::has_shape(sk), "flat without the map");
            continue;
        }
        assert!(sk.find("rig:Hips").is_none(), "renamed");
        let idx = |n: &str| sk.find(n).unwrap_or_else(|| panic!("{n} missing"));
        let parent = |n: &str| sk.joints[idx(n)].parent.map(|p| sk.joints[p].name.as_str());
        assert_eq!(parent("Hips"), Some(sk.joints[0].name.as_str()));
        assert_eq!(parent("Spine"), Some("Hips"));
        assert_eq!(parent("LeftHand"), Some("LeftLowerArm"));
        assert_eq!(parent("RightFoot"), Some("RightLowerLeg"));
        assert!(crate::core::stops::has_shape(sk));
    }
    let errors = |toml: &str| Config::from_toml(toml).unwrap_err().0;
    let e = errors("[[inputs]]\ntype = \"vmc\"\n[inputs.bones]\n\"mixamorig:Hips\" = \"hip\"\n");
    assert!(
        e[0].contains("inputs[0].bones.\"mixamorig:Hips\": \"hip\" is not a HumanBodyBones name (did you mean \"Hips\"?)"),
        "{e:?}"
    );
    let e = errors("[[inputs]]\ntype = \"vmc\"\n[inputs.bones]\na = \"Hips\"\nb = \"Hips\"\n");
    assert!(e[0].contains("\"a\" is renamed \"Hips\" too"), "{e:?}");
    let e = errors("[[inputs]]\ntype = \"koma\"\n[inputs.bones]\na = \"Hips\"\n");
    assert!(
        e[0].contains("inputs[0].bones: a koma input's streams name"),
        "{e:?}"
    );
    // With a skeleton file, the new names are that file's: not checked against Unity's.
    let c = Config::from_toml(
        "[[inputs]]\ntype = \"vmc\"\nskeleton = \"x.bvh\"\n[inputs.bones]\nJ1 = \"LeftKnee\"\n",
    )
    .unwrap();
    assert_eq!(c.inputs[0].bones["J1"], "LeftKnee");
}
