//! Malformed BVH input: each gives a clear error naming the file and line, never a panic.

use koma::bvh;

use crate::common::bundled;

fn err(text: &[u8]) -> String {
    bvh::parse_bytes(text, "take.bvh").unwrap_err().to_string()
}

fn good() -> String {
    std::fs::read_to_string(bundled()).unwrap()
}

#[test]
fn empty_file() {
    assert_eq!(
        err(b""),
        "take.bvh:1: unexpected end of file, expected 'HIERARCHY'"
    );
}

#[test]
fn binary_garbage() {
    let e = err(&[0x00, 0xff, 0x13, 0x37, 0xde, 0xad, 0xbe, 0xef, b'\n', 0x01]);
    assert!(
        e.starts_with("take.bvh:1: expected 'HIERARCHY', found"),
        "{e}"
    );
}

#[test]
fn truncated_in_the_hierarchy() {
    let g = good();
    let cut = &g[..g.find("LeftKnee").unwrap() + 20];
    let e = err(cut.as_bytes());
    assert!(e.starts_with("take.bvh:"), "{e}");
    assert!(e.contains("unexpected end of file"), "{e}");
}

/// A last frame line cut mid-way is treated like a wrong `Frames:` count (issue 14, item 8):
/// a warning naming the line, and the complete frames.
#[test]
fn truncated_in_the_last_frame_line() {
    let g = good();
    let full = bvh::parse(&g, "take.bvh").unwrap().frames();
    let cut = &g[..g.len() - 200];
    let lines = cut.lines().count();
    let m = bvh::parse_bytes(cut.as_bytes(), "take.bvh").unwrap();
    assert_eq!(m.frames(), full - 1);
    let w = m.warnings.join("\n");
    assert!(
        w.contains(&format!(
            "take.bvh:{lines}: the last frame line is cut short"
        )),
        "{w}"
    );
}

#[test]
fn missing_brace() {
    let g = good().replacen("JOINT LeftHip\r\n\t\t{", "JOINT LeftHip\r\n", 1);
    assert!(g.len() < good().len(), "the fixture must change");
    let e = err(g.as_bytes());
    assert!(
        e.contains("expected '{' after JOINT name, found 'OFFSET'"),
        "{e}"
    );
    assert!(e.starts_with("take.bvh:"), "{e}");
}

#[test]
fn unclosed_joint_before_motion() {
    let text = "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 3 Xrotation Yrotation Zrotation\nMOTION\nFrames: 0\nFrame Time: 0.1\n";
    assert_eq!(
        err(text.as_bytes()),
        "take.bvh:6: expected '}' to close joint 'a' before MOTION"
    );
}

#[test]
fn wrong_value_count() {
    // A short line with a frame after it is damage, not a cut: an error (a cut last line
    // only warns, see above).
    let text = "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n}\nMOTION\nFrames: 3\nFrame Time: 0.01\n1 2 3\n1 2\n1 2 3\n";
    assert_eq!(
        err(text.as_bytes()),
        "take.bvh:11: frame 1 has 2 values, expected 3 (one per channel)"
    );
}

#[test]
fn non_numeric_value() {
    let text = "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n}\nMOTION\nFrames: 1\nFrame Time: 0.01\n1 x2 3\n";
    assert_eq!(
        err(text.as_bytes()),
        "take.bvh:10: expected a number in frame 0, found 'x2'"
    );
    let text = text.replace("x2", "nan");
    assert_eq!(
        err(text.as_bytes()),
        "take.bvh:10: non-finite value 'nan' in frame 0"
    );
}

#[test]
fn bad_channel_and_frame_time() {
    let text = "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Wrotation Yrotation\n}\n";
    assert_eq!(
        err(text.as_bytes()),
        "take.bvh:5: expected a channel name (Xposition … Zrotation), found 'Wrotation'"
    );
    let text = "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Zrotation\n}\nMOTION\nFrames: 1\nFrame Time: 0\n1\n";
    assert_eq!(
        err(text.as_bytes()),
        "take.bvh:9: Frame Time 0 s is outside 0.0001–1 s"
    );
}

#[test]
fn read_file_names_a_missing_path() {
    let e = bvh::read_file("/nonexistent/take.bvh")
        .unwrap_err()
        .to_string();
    assert!(e.starts_with("/nonexistent/take.bvh: "), "{e}");
}

#[test]
fn leaf_without_end_site_and_zero_frames_are_fine() {
    let text = "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Xrotation Yrotation\nJOINT b\n{\nOFFSET 0 1 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n}\n}\nMOTION\nFrames: 0\nFrame Time: 0.01\n";
    let m = bvh::parse(text, "t.bvh").unwrap();
    assert_eq!(m.frames(), 0);
    assert_eq!(m.skeleton.joints.len(), 2);
    let a = koma::offline::analysis::analyze(&m, &Default::default(), None);
    assert_eq!(a.total_keys(), 0);
}
