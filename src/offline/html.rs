//! `koma bake … --html take.html`: one self-contained page to scrub through a take — the
//! live previs viewer with the take's messages embedded instead of a WebSocket (no network,
//! no other file: it can be mailed to a director).
//!
//! The data is the bake's own: the pipeline runs over every frame as [`bake`] runs it (the
//! same drawings), the limited poses are [`compose`]d from those drawings at the source
//! rate (what `bake --out-fps source` writes), and the strip gets every frame's part speeds
//! and every key and wall. Poses are decimated to at most [`MAX_POSE_FPS`] a second.
//!
//! [`bake`]: crate::offline::bake::bake

use std::path::Path;

use anyhow::{Context, Result};
use glam::DVec3;

use crate::bvh::Motion;
use crate::core::detect::EventKind;
use crate::core::pipeline::{Output, Pipeline, PipelineConfig};
use crate::core::skeleton::Pose;
use crate::offline::bake::{compose, OutRate};
use crate::protocol::previs::{
    self, kind_letter, Figure, PoseMsg, SpeedRows, Stats, StreamInfo, Tick, INDEX_HTML,
    STEPS_PER_EXTENT, VIEWER_JS,
};

/// Poses a second in the page (the screen's rate; more would only make the file larger).
pub const MAX_POSE_FPS: f64 = 60.0;

/// The page's text for `m` (named `name`) baked with `cfg`.
pub fn page(m: &Motion, name: &str, cfg: &PipelineConfig) -> Result<String> {
    let sk = &m.skeleton;
    let mut pipe = Pipeline::new(sk, m.frame_time, cfg)?;
    let lanes = pipe.keyer().joints().to_vec();
    let mut out = Output::default();
    let mut pose = Pose::default();
    let mut tick = Tick::default();
    let mut drawings = Vec::new();
    let take = |pipe: &Pipeline, out: &Output, tick: &mut Tick| {
        if let Some((f, v)) = previs::part_speeds(pipe) {
            tick.speeds.push(SpeedRows::new(f, pipe.parts().len(), &v));
        }
        for e in &out.joint_events {
            let part = pipe.parts().of_joint[lanes[e.lane]] as u16;
            match e.kind {
                EventKind::Key => tick.keys.push((part, e.frame)),
                EventKind::Wall => tick.walls.push((part, e.frame)),
            }
        }
    };
    for f in 0..m.frames() {
        sk.pose_into(m.frame(f), &mut pose);
        out.clear();
        pipe.push(sk, &pose, &mut out);
        take(&pipe, &out, &mut tick);
        drawings.extend_from_slice(&out.drawings);
    }
    out.clear();
    pipe.finish(&mut out);
    take(&pipe, &out, &mut tick);
    drawings.extend_from_slice(&out.drawings);
    let parts = pipe.parts().clone();
    let limited = compose(m, &drawings, &parts, cfg.grid_fps, OutRate::Source);

    let figure = Figure::of(sk);
    let first = (m.frames() > 0).then(|| sk.pose(m.frame(0)));
    let q = STEPS_PER_EXTENT / first.as_ref().map_or(1.0, |p| figure.extent(p));
    let mut info = StreamInfo::new(0, name, sk, &figure);
    info.fps = m.fps();
    info.grid_fps = cfg.grid_fps;
    info.delay_ms = cfg.output_delay_s.unwrap_or(0.0) * 1e3;
    info.parts = parts.names.iter().map(|n| n.as_str()).collect();
    info.q = q;
    info.offline = true;
    let mut msgs = vec![previs::stream_message(&info)];

    // (A 120 fps file says 0.00833333: its rate is a hair over 120.)
    let step = (m.fps() / MAX_POSE_FPS - 1e-3).ceil().max(1.0) as usize;
    let mut pos: Vec<DVec3> = Vec::new();
    let mut encode = |values: &[f64], f: usize| {
        sk.pose_into(values, &mut pose);
        figure.positions(&pose, &mut pos);
        let mut p = Vec::with_capacity(pos.len() * 3);
        previs::quantize(&pos, q, &mut p);
        PoseMsg { f, p }
    };
    let last = m.frames().saturating_sub(1);
    for f in (0..m.frames())
        .step_by(step)
        .chain((!last.is_multiple_of(step)).then_some(last))
    {
        let t = Tick {
            id: 0,
            raw: Some(encode(m.frame(f), f)),
            lim: Some(encode(limited.frame(f), f)),
            ..Tick::default()
        };
        msgs.push(previs::tick_message(&t));
    }
    tick.id = 0;
    tick.drawings = drawings
        .iter()
        .map(|d| {
            let f = (d.source_time / m.frame_time).round() as usize;
            (d.part as u16, d.grid_frame, kind_letter(d.kind), f)
        })
        .collect();
    let secs = m.frames().saturating_sub(1) as f64 * m.frame_time;
    tick.stats = Some(Stats {
        frames_in: m.frames() as u64,
        drawings: drawings.len() as u64,
        drawings_per_s: if secs > 0.0 {
            drawings.len() as f64 / secs
        } else {
            0.0
        },
        delay_ms: info.delay_ms,
        ..Stats::default()
    });
    msgs.push(previs::tick_message(&tick));
    Ok(embed(&msgs))
}

/// The page with `msgs` (JSON texts) embedded and the viewer inlined.
fn embed(msgs: &[String]) -> String {
    // No `<`, `>` or `&` at all inside the script element (`</script>` would end it, `<!--`
    // would swallow the viewer after it): JSON has them only inside strings, where `\u003c`
    // … read back the same.
    let data = format!("[{}]", msgs.join(",\n"))
        .replace('<', "\\u003c")
        .replace('>', "\\u003e")
        .replace('&', "\\u0026");
    let script = format!("<script>\n{VIEWER_JS}</script>");
    INDEX_HTML
        .replace(
            "<!--KOMA-DATA-->",
            &format!("<script type=\"application/json\" id=\"koma-data\">{data}</script>"),
        )
        .replace("<script src=\"viewer.js\"></script>", &script)
        .replace(
            "<title>koma previs</title>",
            "<title>koma previs (take)</title>",
        )
}

/// Writes the page for `m` to `path`.
pub fn write(path: &Path, m: &Motion, name: &str, cfg: &PipelineConfig) -> Result<()> {
    let text = page(m, name, cfg)?;
    crate::files::write(path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_page_is_whole_and_its_data_parses() {
        let m = crate::bvh::parse_bytes(crate::peers::demo::BUNDLED, "cmu").unwrap();
        let frames = 240;
        let m = Motion {
            values: m.values[..frames * m.skeleton.channel_count()].to_vec(),
            ..m
        };
        let text = page(&m, "take</script>", &PipelineConfig::default()).unwrap();
        assert!(!VIEWER_JS.contains("</script"));
        assert!(!text.contains("src=\"viewer.js\""), "the viewer is inlined");
        let start = text.find("id=\"koma-data\">").unwrap() + "id=\"koma-data\">".len();
        let end = start + text[start..].find("</script>").unwrap();
        let v: serde_json::Value = serde_json::from_str(&text[start..end]).unwrap();
        let msgs = v.as_array().unwrap();
        assert_eq!(msgs[0]["type"], "stream");
        assert_eq!(msgs[0]["name"], "take</script>");
        assert_eq!(msgs[0]["offline"], true);
        // 120 fps decimated to 60: every other frame, and the last.
        let poses: Vec<u64> = msgs.iter().filter_map(|m| m["lim"]["f"].as_u64()).collect();
        assert_eq!(poses.len(), 121);
        assert_eq!(poses[1], 2);
        assert_eq!(*poses.last().unwrap(), 239);
        let last = msgs.last().unwrap();
        assert!(!last["drawings"].as_array().unwrap().is_empty());
        let speeds: u64 = last["speeds"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r["v"].as_array().unwrap().len() as u64)
            .sum();
        assert!(speeds >= 200, "{speeds} speed values");
    }
}
