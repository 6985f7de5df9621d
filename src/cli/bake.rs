//! `koma bake` and `koma plot --view timing`: a file baked to limited animation, its report,
//! and the timing figure of its drawings.

use std::path::Path;

use anyhow::{bail, Context, Result};

use super::analyze::joint_indices;
use super::load;
use crate::bvh;
use crate::core::pipeline::{PartKeySource, PartsFile, PipelineConfig};
use crate::offline::analysis::analyze_with_curves;
use crate::offline::bake::{bake, BakeOptions, OutRate, WRITE_OPTIONS};
use crate::offline::gltf::{self, GltfOptions};
use crate::offline::plot::{timing_svg, TimingFigure};

/// Where `koma bake` writes one take: the limited BVH, the glTF, or both.
pub(super) struct BakeOutputs<'a> {
    pub bvh: Option<&'a Path>,
    pub gltf: Option<&'a Path>,
    pub gltf_options: GltfOptions,
}

pub(super) fn cmd_bake(
    file: &Path,
    outputs: &BakeOutputs,
    out_fps: &str,
    report: Option<&Path>,
    html: Option<&Path>,
    json: bool,
    cfg: &PipelineConfig,
) -> Result<()> {
    let m = load(file)?;
    if let Some(parts) = &cfg.parts {
        for p in crate::core::pipeline::Parts::problems(parts, &m.skeleton) {
            eprintln!("koma: {}: parts: {p}", file.display());
        }
    }
    if cfg.part_keys == PartKeySource::Joints {
        // Stops are found at their own scales (50–200 ms), whatever --window says.
        super::warn_long_window(&m, &cfg.keys);
    }
    let out = out_rate(out_fps, cfg)?;
    let b = bake(
        &m,
        &BakeOptions {
            pipeline: cfg.clone(),
            out,
        },
    )?;
    if let Some(output) = outputs.bvh {
        bvh::write_file(output, &b.motion, WRITE_OPTIONS)?;
    }
    let name = file
        .file_name()
        .map(|f| f.to_string_lossy().to_string())
        .unwrap_or_default();
    let gltf = outputs
        .gltf
        .map(|g| gltf::write_file(g, &m, &b, &name, &outputs.gltf_options).map(|s| (g, s)))
        .transpose()?;
    let r = b.report(&m, &name);
    if let Some(h) = html {
        // The stream's name as `koma replay` gives it: the file's stem.
        let stream = file
            .file_stem()
            .map(|f| f.to_string_lossy().to_string())
            .unwrap_or_default();
        crate::offline::html::write(h, &m, &stream, cfg)?;
        if !json {
            println!(
                "wrote {} (the previs page: open it in a browser)",
                h.display()
            );
        }
    }
    if json {
        if let Some(rp) = report {
            crate::files::write(rp, serde_json::to_string_pretty(&r)?.as_bytes())
                .with_context(|| format!("writing {}", rp.display()))?;
        }
        let mut v = serde_json::to_value(&r)?;
        if let Some(o) = v.as_object_mut() {
            o.remove("drawings");
            o.insert(
                "output".into(),
                outputs.bvh.map(|p| p.display().to_string()).into(),
            );
            o.insert("output_frames".into(), b.motion.frames().into());
            o.insert("output_frame_time".into(), b.motion.frame_time.into());
            if let Some((g, s)) = &gltf {
                let mut v = serde_json::to_value(s)?;
                if let Some(o) = v.as_object_mut() {
                    o.insert("path".into(), g.display().to_string().into());
                }
                o.insert("gltf".into(), v);
            }
            o.insert(
                "report".into(),
                report.map(|p| p.display().to_string()).into(),
            );
            o.insert("html".into(), html.map(|p| p.display().to_string()).into());
        }
        println!("{}", serde_json::to_string(&v)?);
        return Ok(());
    }
    if r.source_seconds < 1.0 / r.grid_fps {
        eprintln!(
            "warning: {} lasts {:.3} s, less than one grid frame ({:.3} s at {} fps): its frames share one drawing",
            file.display(),
            r.source_seconds,
            1.0 / r.grid_fps,
            r.grid_fps
        );
    }
    println!(
        "{}: {:.2} s → {} drawing{}, {:.2} drawings/s (grid {} fps)",
        file.display(),
        r.source_seconds,
        b.drawings.len(),
        if b.drawings.len() == 1 { "" } else { "s" },
        r.drawings_per_second,
        r.grid_fps
    );
    for p in &r.parts {
        let hist: Vec<String> = p
            .hold_histogram
            .iter()
            .map(|(h, n)| format!("{h}:{n}"))
            .collect();
        println!(
            "  part {:<8} on {}  {:>4} drawing{} ({} keys)  {:.2}/s  holds {}",
            p.part,
            p.on,
            p.drawings,
            if p.drawings == 1 { "" } else { "s" },
            p.keys,
            p.drawings_per_second,
            hist.join(" ")
        );
    }
    let (k, n) = (&r.key_pose_error, &r.naive_key_pose_error);
    println!(
        "  key poses ({} keys), best drawing within ±1 grid frame: koma {:.3} units / {:.2}°, naive stepping {:.3} units / {:.2}° (body extent {:.1})",
        k.keys, k.mean_position_error, k.mean_rotation_error_deg, n.mean_position_error, n.mean_rotation_error_deg, k.body_extent
    );
    if let Some(s) = &r.score {
        println!(
            "  stops: ratio {} and extremes: ratio {} against naive stepping (1 = naive, 0 = every one exact; koma score for the table)",
            s.ratio.map_or("n/a".into(), |r| format!("{r:.3}")),
            s.extremes.ratio.map_or("n/a".into(), |r| format!("{r:.3}"))
        );
    }
    if let Some(rp) = report {
        crate::files::write(rp, serde_json::to_string_pretty(&r)?.as_bytes())
            .with_context(|| format!("writing {}", rp.display()))?;
        println!("wrote {}", rp.display());
    }
    if let Some(output) = outputs.bvh {
        println!(
            "wrote {} ({} frames at {:.3} s)",
            output.display(),
            b.motion.frames(),
            b.motion.frame_time
        );
    }
    if let Some((g, s)) = gltf {
        println!("wrote {} ({})", g.display(), gltf_line(&s));
    }
    Ok(())
}

/// What a written glTF holds, in one line.
pub(super) fn gltf_line(s: &gltf::GltfSummary) -> String {
    format!(
        "glTF 2.0, {} bytes: {} joints, {} drawings as {} STEP key times over {} channels{}; \
         scaled as {} ({} m per file unit: the figure is {:.2} m tall; --gltf-scale to change)",
        s.bytes,
        s.joints,
        s.drawings,
        s.key_times,
        s.channels,
        if s.source_animation {
            ", and the source as a LINEAR animation"
        } else {
            ""
        },
        s.units.unit,
        s.units.metres_per_unit,
        s.units.figure_m()
    )
}

/// `--out-fps`: `source`, `grid` or a number within [`settings::out_fps`]'s range.
pub(super) fn out_rate(out_fps: &str, cfg: &PipelineConfig) -> Result<OutRate> {
    Ok(match out_fps {
        "source" => OutRate::Source,
        "grid" => OutRate::Fps(cfg.grid_fps),
        v => match v.parse::<f64>() {
            Ok(f) => OutRate::Fps(
                crate::core::settings::out_fps(f).map_err(|e| anyhow::anyhow!("--out-fps: {e}"))?,
            ),
            _ => bail!("--out-fps: expected 'source', 'grid' or a number, found '{v}'"),
        },
    })
}

pub(super) fn cmd_plot_timing(
    file: &Path,
    cfg: &PipelineConfig,
    joint: &str,
    out: &Path,
    range_s: Option<(f64, f64)>,
) -> Result<()> {
    let m = load(file)?;
    if cfg.part_keys == PartKeySource::Joints {
        // Stops are found at their own scales (50–200 ms), whatever --window says.
        super::warn_long_window(&m, &cfg.keys);
    }
    let j = joint_indices(&m, &[joint.to_string()])?.unwrap()[0];
    let (_, curves) = analyze_with_curves(&m, &cfg.keys, j);
    let b = bake(
        &m,
        &BakeOptions {
            pipeline: cfg.clone(),
            out: OutRate::Source,
        },
    )?;
    let part = b.parts.of_joint[j];
    let drawings: Vec<_> = b
        .drawings
        .iter()
        .filter(|d| d.part == part)
        .copied()
        .collect();
    let title = format!(
        "{} — {} (part {}): drawings on {}s at {} fps",
        file.file_name()
            .map(|f| f.to_string_lossy())
            .unwrap_or_default(),
        m.skeleton.joints[j].name,
        b.parts.names[part],
        b.parts.on[part],
        cfg.grid_fps
    );
    timing_svg(
        out,
        &TimingFigure {
            title,
            frame_time: m.frame_time,
            grid_fps: cfg.grid_fps,
            filtered: &curves.filtered,
            drawings: &drawings,
            range_s,
        },
    )?;
    eprintln!("wrote {} ({} drawings)", out.display(), drawings.len());
    Ok(())
}

/// `koma score`: the table (or JSON) of a limited animation against its source.
pub fn cmd_score(
    source: &Path,
    limited: &Path,
    on: u32,
    grid_fps: f64,
    parts: Option<&Path>,
    reading: crate::offline::score::ExtremeReading,
    json: bool,
) -> Result<()> {
    let src = load(source)?;
    let lim = load(limited)?;
    let opts = crate::offline::score::ScoreOptions {
        grid_fps,
        on,
        parts: parts.map(PartsFile::load).transpose()?,
        extremes_reading: reading,
    };
    let s = crate::offline::score::score(&src, &lim, &opts)
        .with_context(|| format!("{} against {}", limited.display(), source.display()))?;
    if json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        print!("{}: {}", limited.display(), s.table());
    }
    Ok(())
}
