//! Offline core benchmark: parse and key analysis on the largest corpus file and on a
//! generated 1,000,000-frame, 30-joint file. Prints numbers; asserts nothing about speed.
//!
//! Run: `cargo bench --bench core` (or `tools/bench`). Set `KOMA_BENCH_FRAMES` for another
//! generated length. Peak memory is read from `/proc/self/status` (VmHWM) of a child process
//! that does only parse + analysis, so the figure is that of `koma keys`.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use koma::bvh;
use koma::core::keys::KeyParams;
use koma::offline::analysis::analyze;

fn vm_hwm_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// A 30-joint chain-and-limbs skeleton with smooth motion plus jitter, 100 fps.
fn generate(path: &Path, frames: usize) {
    let joints = 30;
    let mut f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    writeln!(f, "HIERARCHY\nROOT j0\n{{\n\tOFFSET 0 0 0\n\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation").unwrap();
    for j in 1..joints {
        writeln!(
            f,
            "JOINT j{j}\n{{\n\tOFFSET 0 {} 0\n\tCHANNELS 3 Zrotation Xrotation Yrotation",
            5 + j % 7
        )
        .unwrap();
    }
    writeln!(f, "End Site\n{{\n\tOFFSET 0 1 0\n}}").unwrap();
    for _ in 0..joints {
        writeln!(f, "}}").unwrap();
    }
    writeln!(f, "MOTION\nFrames: {frames}\nFrame Time: 0.01").unwrap();
    let mut rng: u64 = 0x9e3779b97f4a7c15;
    let mut line = String::new();
    use std::fmt::Write as _;
    for t in 0..frames {
        line.clear();
        let ts = t as f64 * 0.01;
        let _ = write!(
            line,
            "{:.4} {:.4} {:.4}",
            ts.sin() * 50.0,
            90.0 + (ts * 2.0).sin(),
            ts * 10.0
        );
        for j in 0..joints {
            for a in 0..3 {
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                let noise = (rng >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
                let v = 40.0 * (ts * (0.7 + 0.1 * j as f64) + a as f64).sin() + 0.3 * noise;
                let _ = write!(line, " {v:.4}");
            }
        }
        line.push('\n');
        f.write_all(line.as_bytes()).unwrap();
    }
    f.flush().unwrap();
}

struct Row {
    name: String,
    bytes: u64,
    frames: usize,
    joints: usize,
    parse_s: f64,
    keys_s: f64,
    paper_s: f64,
    hwm: u64,
    bake_s: f64,
}

/// Parse + analyse in this process; prints one machine-readable line for the parent.
fn child(path: &Path) {
    let t0 = Instant::now();
    let m = bvh::read_file(path).unwrap();
    let parse_s = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let a = analyze(&m, &KeyParams::default(), None);
    let keys_s = t1.elapsed().as_secs_f64();
    let t2 = Instant::now();
    let b = analyze(&m, &KeyParams::paper(), None);
    let paper_s = t2.elapsed().as_secs_f64();
    let t3 = Instant::now();
    let baked =
        koma::offline::bake::bake(&m, &koma::offline::bake::BakeOptions::default()).unwrap();
    let bake_s = t3.elapsed().as_secs_f64();
    std::hint::black_box((a.total_keys(), b.total_keys(), baked.drawings.len()));
    println!(
        "ROW {} {} {} {parse_s} {keys_s} {paper_s} {} {bake_s}",
        m.frames(),
        m.skeleton.rotating_joints().len(),
        std::fs::metadata(path).unwrap().len(),
        vm_hwm_bytes().unwrap_or(0)
    );
}

fn measure(path: &Path) -> Row {
    let exe = std::env::current_exe().unwrap();
    let out = std::process::Command::new(exe)
        .arg("--child")
        .arg(path)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .find(|l| l.starts_with("ROW "))
        .unwrap_or_else(|| panic!("child failed: {}", String::from_utf8_lossy(&out.stderr)));
    let v: Vec<&str> = line.split_whitespace().collect();
    Row {
        name: path.file_name().unwrap().to_string_lossy().to_string(),
        frames: v[1].parse().unwrap(),
        joints: v[2].parse().unwrap(),
        bytes: v[3].parse().unwrap(),
        parse_s: v[4].parse().unwrap(),
        keys_s: v[5].parse().unwrap(),
        paper_s: v[6].parse().unwrap(),
        hwm: v[7].parse().unwrap(),
        bake_s: v[8].parse().unwrap(),
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--child") {
        child(Path::new(&args[i + 1]));
        return;
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let frames: usize = std::env::var("KOMA_BENCH_FRAMES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1_000_000);
    let dir = root.join("target/bench-data");
    std::fs::create_dir_all(&dir).unwrap();
    let generated = dir.join(format!("generated-{frames}.bvh"));
    if !generated.exists() {
        eprintln!(
            "generating {} ({frames} frames, 30 joints)…",
            generated.display()
        );
        generate(&generated, frames);
    }
    let mut files = vec![root.join("../shared/data/bvh/assimp_Boxing_Toes.bvh")];
    files.retain(|p| p.exists());
    files.push(generated);
    println!("koma core benchmark — one thread; targets: parse ≥ 150 MB/s, keys ≥ 2 M frames/s (30 joints), bake ≥ 1 M frames/s, peak memory ≤ 3× file");
    println!(
        "{:<34} {:>9} {:>7} {:>6} {:>11} {:>16} {:>16} {:>12} {:>14}",
        "file",
        "MB",
        "frames",
        "joints",
        "parse MB/s",
        "keys(koma) fr/s",
        "keys(paper) fr/s",
        "bake fr/s",
        "peak mem/file"
    );
    for f in files {
        let r = measure(&f);
        let mb = r.bytes as f64 / 1e6;
        println!(
            "{:<34} {:>9.1} {:>7} {:>6} {:>11.1} {:>16.0} {:>16.0} {:>12.0} {:>13.2}×",
            r.name,
            mb,
            r.frames,
            r.joints,
            mb / r.parse_s,
            r.frames as f64 / r.keys_s,
            r.frames as f64 / r.paper_s,
            r.frames as f64 / r.bake_s,
            r.hwm as f64 / r.bytes as f64
        );
    }
}
