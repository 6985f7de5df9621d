//! `koma keys`, `koma sweep` and `koma plot` (speed view): the keys of a file, as a table or
//! JSON, over a sweep of settings, or as an SVG figure.

use std::path::Path;

use anyhow::{bail, Result};
use serde_json::json;

use super::load;
use crate::bvh::Motion;
use crate::core::detect::Rule;
use crate::core::keys::KeyParams;
use crate::core::signal::{Span, SpeedKind};
use crate::offline::analysis::{analyze, analyze_with_curves, Analysis};
use crate::offline::plot::{speed_svg, SpeedFigure};

pub(super) fn joint_indices(m: &Motion, names: &[String]) -> Result<Option<Vec<usize>>> {
    if names.is_empty() {
        return Ok(None);
    }
    let mut out = Vec::new();
    // `--joints "LeftHand, RightHand"`: the spaces around commas are not part of the names.
    for n in names.iter().map(|n| n.trim()).filter(|n| !n.is_empty()) {
        match m.skeleton.find(n) {
            Some(i) if m.skeleton.joints[i].has_rotation() => out.push(i),
            Some(_) => bail!("joint '{n}' has no rotation channels"),
            None => {
                let all: Vec<&str> = m.skeleton.joints.iter().map(|j| j.name.as_str()).collect();
                bail!("no joint named '{n}'; the joints are: {}", all.join(", "));
            }
        }
    }
    Ok(Some(out))
}

/// A value as the command line spells it (`koma`, `rotation`, `centered`), not its Rust name.
pub(super) use crate::core::settings::word;

pub(super) fn params_json(p: &KeyParams, a: &Analysis) -> serde_json::Value {
    let r = &a.resolved;
    let mut v = json!({
        "window": r.window_frames,
        "lookahead": r.detect.lookahead,
        "filter": p.filter,
        "speed": p.speed,
        "rule": p.rule,
        "eps": p.eps,
        "window_spec": p.window_or_default().to_string(),
        "lookahead_spec": p.lookahead_or_default().to_string(),
        "delay_compensation": r.delay_comp_frames,
    });
    if p.rule == Rule::Koma {
        v["min_rise"] = json!(p.min_rise);
        v["rise_frac"] = json!(p.rise_frac);
        v["min_gap"] = json!(r.detect.min_gap);
        v["min_gap_spec"] = json!(p.min_gap.to_string());
        v["settle"] = json!(p.settle);
    }
    v
}

/// The `koma keys --json` document.
pub fn keys_json(file: &Path, p: &KeyParams, a: &Analysis) -> serde_json::Value {
    json!({
        "file": file.file_name().map(|f| f.to_string_lossy().to_string()).unwrap_or_default(),
        "frames": a.frames,
        "frame_time": a.frame_time,
        "params": params_json(p, a),
        "joints": a.joints,
        "total_keys": a.total_keys(),
        "union_keys": a.union_keys(),
    })
}

pub(super) fn cmd_keys(file: &Path, p: &KeyParams, joints: &[String], as_json: bool) -> Result<()> {
    let m = load(file)?;
    super::warn_long_window(&m, p);
    let sel = joint_indices(&m, joints)?;
    let a = analyze(&m, p, sel.as_deref());
    if as_json {
        println!("{}", serde_json::to_string(&keys_json(file, p, &a))?);
        return Ok(());
    }
    let secs = a.frames as f64 * a.frame_time;
    println!(
        "{}: {} frames at {:.1} fps ({:.2} s); --rule {}, --speed {}, --filter {}, window {} frames, lookahead {} frames",
        file.display(),
        a.frames,
        1.0 / a.frame_time,
        secs,
        word(&p.rule),
        word(&p.speed),
        word(&p.filter),
        a.resolved.window_frames,
        a.resolved.detect.lookahead
    );
    println!(
        "{:<24} {:>6} {:>6} {:>8}  key frames",
        "joint", "keys", "walls", "keys/s"
    );
    for j in &a.joints {
        let list: Vec<String> = j.keys.iter().map(|k| k.to_string()).collect();
        let mut shown = list.iter().take(12).cloned().collect::<Vec<_>>().join(" ");
        if list.len() > 12 {
            shown.push_str(" …");
        }
        println!(
            "{:<24} {:>6} {:>6} {:>8.2}  {}",
            j.name,
            j.keys.len(),
            j.walls.len(),
            j.keys.len() as f64 / secs.max(1e-9),
            shown
        );
    }
    println!(
        "total: {} keys, {} walls, {} distinct key frames, {:.2} keys per joint per second",
        a.total_keys(),
        a.total_walls(),
        a.union_keys().len(),
        a.total_keys() as f64 / (a.joints.len().max(1) as f64 * secs.max(1e-9))
    );
    Ok(())
}

pub(super) fn cmd_sweep(
    file: &Path,
    base: &KeyParams,
    windows: &[Span],
    lookaheads: &[Span],
    as_json: bool,
) -> Result<()> {
    let m = load(file)?;
    let mut rows = Vec::new();
    for &w in windows {
        for &k in lookaheads {
            let p = KeyParams {
                window: Some(w),
                lookahead: Some(k),
                ..base.clone()
            };
            super::warn_long_window(&m, &p);
            let a = analyze(&m, &p, None);
            rows.push(json!({
                "window": a.resolved.window_frames,
                "lookahead": a.resolved.detect.lookahead,
                "window_spec": w.to_string(),
                "lookahead_spec": k.to_string(),
                "total_keys": a.total_keys(),
                "distinct_key_frames": a.union_keys().len(),
            }));
        }
    }
    if as_json {
        let doc = json!({
            "file": file.file_name().map(|f| f.to_string_lossy().to_string()).unwrap_or_default(),
            "frames": m.frames(),
            "frame_time": m.frame_time,
            "rule": base.rule,
            "rows": rows,
        });
        println!("{}", serde_json::to_string(&doc)?);
        return Ok(());
    }
    println!(
        "{}: {} frames at {:.1} fps, --rule {}",
        file.display(),
        m.frames(),
        m.fps(),
        word(&base.rule)
    );
    println!(
        "{:>7} {:>10} {:>11} {:>20}",
        "window", "lookahead", "total keys", "distinct key frames"
    );
    for r in &rows {
        println!(
            "{:>7} {:>10} {:>11} {:>20}",
            r["window"].as_u64().unwrap_or(0),
            r["lookahead"].as_u64().unwrap_or(0),
            r["total_keys"].as_u64().unwrap_or(0),
            r["distinct_key_frames"].as_u64().unwrap_or(0)
        );
    }
    Ok(())
}

pub(super) fn cmd_plot(file: &Path, p: &KeyParams, joint: &str, out: &Path) -> Result<()> {
    let m = load(file)?;
    super::warn_long_window(&m, p);
    let j = joint_indices(&m, &[joint.to_string()])?.unwrap()[0];
    let (a, curves) = analyze_with_curves(&m, p, j);
    let jk = &a.joints[0];
    let unit = match p.speed {
        SpeedKind::Rotation => "rad/s",
        SpeedKind::Position => "units/s",
        SpeedKind::Combined => "mixed",
    };
    let title = format!(
        "{} — {}: {} rule, window {} frames, K = {}",
        file.file_name()
            .map(|f| f.to_string_lossy())
            .unwrap_or_default(),
        jk.name,
        word(&p.rule),
        a.resolved.window_frames,
        a.resolved.detect.lookahead
    );
    speed_svg(
        out,
        &SpeedFigure {
            title,
            frame_time: m.frame_time,
            unit,
            raw: &curves.raw,
            filtered: &curves.filtered,
            keys: &jk.keys,
            walls: &jk.walls,
        },
    )?;
    eprintln!(
        "wrote {} ({} keys, {} walls)",
        out.display(),
        jk.keys.len(),
        jk.walls.len()
    );
    Ok(())
}
