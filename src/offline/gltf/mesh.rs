//! The visible stand-in for a body in the glTF: one octahedral bone (the shape Blender draws
//! for bones) from each joint to each of its children and to its End Site, skinned rigidly to
//! that joint, so a viewer that shows only meshes shows the animation.
//!
//! Owns: [`bone_mesh`]. Pure geometry on the bind pose, in metres; knows nothing of glTF's
//! JSON or buffers.
//!
//! Invariants: every triangle faces outward (counter-clockwise seen from outside, as glTF
//! front faces are); every vertex has exactly one joint, with weight 1; a segment shorter
//! than [`MIN_BONE_M`] is left out, and a skeleton with no segment at all gets a small
//! octahedron at each joint, so the mesh is never empty.

use glam::DVec3;

/// Segments shorter than this (metres) are not drawn.
pub const MIN_BONE_M: f64 = 1e-4;

/// An octahedral bone's width, as a fraction of its length, and where along it the width is.
const WIDTH_FRAC: f64 = 0.1;
const WAIST_FRAC: f64 = 0.2;

/// Half the size of the marker drawn at each joint when the skeleton has no segment (metres).
const MARKER_M: f64 = 0.03;

/// Triangles with their vertices' positions (bind pose, metres) and joints.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct BoneMesh {
    pub positions: Vec<[f32; 3]>,
    /// The one joint each vertex follows (an index into the skeleton's joints).
    pub joints: Vec<u16>,
    pub indices: Vec<u32>,
}

impl BoneMesh {
    /// Adds an octahedron with tips `a` and `b` and its four waist vertices, all on `joint`.
    fn octahedron(&mut self, a: DVec3, b: DVec3, waist: [DVec3; 4], joint: u16) {
        let base = self.positions.len() as u32;
        let centre = (a + b + waist.iter().sum::<DVec3>()) / 6.0;
        for p in [a, b].iter().chain(&waist) {
            self.positions.push([p.x as f32, p.y as f32, p.z as f32]);
            self.joints.push(joint);
        }
        let pos = |i: u32| {
            let p = self.positions[(base + i) as usize];
            DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64)
        };
        let mut tris = Vec::with_capacity(8);
        for i in 0..4u32 {
            let (w0, w1) = (2 + i, 2 + (i + 1) % 4);
            tris.push([0, w0, w1]);
            tris.push([1, w1, w0]);
        }
        for [x, y, z] in tris {
            let (px, py, pz) = (pos(x), pos(y), pos(z));
            let normal = (py - px).cross(pz - px);
            let outward = (px + py + pz) / 3.0 - centre;
            let [y, z] = if normal.dot(outward) < 0.0 {
                [z, y]
            } else {
                [y, z]
            };
            self.indices.extend([base + x, base + y, base + z]);
        }
    }

    /// A bone from `a` to `b` on `joint`.
    fn bone(&mut self, a: DVec3, b: DVec3, joint: u16) {
        let axis = b - a;
        let len = axis.length();
        let d = axis / len;
        // Any direction not along the bone gives the waist's plane.
        let helper = if d.x.abs() < 0.9 { DVec3::X } else { DVec3::Y };
        let u = d.cross(helper).normalize() * (WIDTH_FRAC * len);
        let v = d.cross(u).normalize() * (WIDTH_FRAC * len);
        let w = a + d * (WAIST_FRAC * len);
        self.octahedron(a, b, [w + u, w + v, w - u, w - v], joint);
    }

    /// A small octahedron centred on `c`.
    fn marker(&mut self, c: DVec3, joint: u16) {
        let r = MARKER_M;
        let (x, z) = (DVec3::X * r, DVec3::Z * r);
        self.octahedron(
            c - DVec3::Y * r,
            c + DVec3::Y * r,
            [c + x, c + z, c - x, c - z],
            joint,
        );
    }
}

/// The bone mesh of a skeleton in its bind pose: `world[j]` is joint `j`'s position and
/// `parent[j]` its parent; `end_sites` are End Site tips as (joint, position). Joint indices
/// must fit in 16 bits (the caller checks).
pub fn bone_mesh(
    world: &[DVec3],
    parent: &[Option<usize>],
    end_sites: &[(usize, DVec3)],
) -> BoneMesh {
    let mut m = BoneMesh::default();
    let segments = parent
        .iter()
        .enumerate()
        .filter_map(|(c, p)| p.map(|p| (p, world[c])))
        .chain(end_sites.iter().copied());
    for (j, tip) in segments {
        if (tip - world[j]).length() >= MIN_BONE_M {
            m.bone(world[j], tip, j as u16);
        }
    }
    if m.indices.is_empty() {
        for (j, &c) in world.iter().enumerate() {
            m.marker(c, j as u16);
        }
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every triangle of a closed convex solid faces away from its centre, and the solid is
    /// closed: each edge is used once in each direction.
    fn check_closed_and_outward(m: &BoneMesh) {
        let p = |i: u32| {
            let v = m.positions[i as usize];
            DVec3::new(v[0] as f64, v[1] as f64, v[2] as f64)
        };
        for oct in m.indices.chunks(24) {
            let verts: Vec<u32> = oct.to_vec();
            let centre = verts.iter().map(|&i| p(i)).sum::<DVec3>() / verts.len() as f64;
            let mut edges = std::collections::HashMap::new();
            for t in oct.chunks(3) {
                let n = (p(t[1]) - p(t[0])).cross(p(t[2]) - p(t[0]));
                let out = (p(t[0]) + p(t[1]) + p(t[2])) / 3.0 - centre;
                assert!(n.dot(out) > 0.0, "triangle {t:?} faces inward");
                for k in 0..3 {
                    *edges.entry((t[k], t[(k + 1) % 3])).or_insert(0) += 1;
                }
            }
            for (&(a, b), &n) in &edges {
                assert_eq!(n, 1, "edge {a}-{b}");
                assert_eq!(edges.get(&(b, a)), Some(&1), "edge {b}-{a} missing");
            }
        }
    }

    #[test]
    fn one_closed_outward_octahedron_per_segment_on_its_parent_joint() {
        let world = [
            DVec3::ZERO,
            DVec3::new(0.0, 0.5, 0.0),
            DVec3::new(0.3, 0.5, 0.0),
            // Zero length: no bone.
            DVec3::new(0.3, 0.5, 0.0),
        ];
        let parent = [None, Some(0), Some(1), Some(2)];
        let ends = [(3, DVec3::new(0.3, 0.5, 0.2))];
        let m = bone_mesh(&world, &parent, &ends);
        assert_eq!(m.positions.len(), 3 * 6);
        assert_eq!(m.indices.len(), 3 * 24);
        assert_eq!(&m.joints[0..6], &[0; 6]);
        assert_eq!(&m.joints[6..12], &[1; 6]);
        assert_eq!(&m.joints[12..18], &[3; 6]);
        // The first bone's tips are its two joints.
        assert_eq!(m.positions[0], [0.0, 0.0, 0.0]);
        assert_eq!(m.positions[1], [0.0, 0.5, 0.0]);
        check_closed_and_outward(&m);
    }

    #[test]
    fn a_skeleton_without_segments_gets_a_marker_per_joint() {
        let m = bone_mesh(&[DVec3::ONE, DVec3::ONE], &[None, Some(0)], &[]);
        assert_eq!(m.positions.len(), 12);
        assert_eq!(m.joints, [[0u16; 6], [1; 6]].concat());
        check_closed_and_outward(&m);
    }
}
