//! TOML → [`Config`], section by section: each table's keys read with their defaults and
//! checked (with [`reader`](super::reader)'s typed readers, every problem collected), then
//! the checks across sections (two sockets on one port, an output aimed at an input of this
//! daemon, targets refused: see [`checks`]).

use std::net::SocketAddr;
use std::path::PathBuf;

use toml::Value;

use super::reader::{join, line_column, Ctx, Table};
use super::{
    checks, word, Config, ConfigErrors, Control, Input, InputKind, Limits, Passthrough,
    PipelineSection, Sink, SinkKind, Web, MAX_WORKERS,
};
use crate::core::keys::KeyParams;
use crate::core::settings;
use crate::core::signal::{FilterKind, Span};

impl Config {
    /// Parses and validates; every error is reported. A key left out takes its default; so
    /// do `inputs` and `outputs` left out (an empty list is none).
    pub fn from_toml(text: &str) -> Result<Config, ConfigErrors> {
        let root: Table = toml::from_str(text).map_err(|e| {
            let at = e.span().map(|s| line_column(text, s.start));
            ConfigErrors(vec![match at {
                Some((line, col)) => format!("line {line}, column {col}: {}", e.message()),
                None => format!("syntax: {}", e.message()),
            }])
        })?;
        let mut c = Ctx { errors: Vec::new() };
        c.known(
            &root,
            "",
            &["pipeline", "limits", "control", "web", "inputs", "outputs"],
        );
        let empty = Table::new();
        let [p, l, ct, w] = ["pipeline", "limits", "control", "web"]
            .map(|key| c.table(&root, "", key).unwrap_or(&empty));
        let pipeline = read_pipeline(&mut c, p);
        let limits = read_limits(&mut c, l);
        let control = read_control(&mut c, ct);
        let web = read_web(&mut c, w);
        let defaults = Config::default();

        let inputs = match c.array(&root, "", "inputs") {
            None => defaults.inputs,
            Some(list) => {
                let mut inputs = Vec::new();
                for (i, v) in list.iter().enumerate() {
                    let path = format!("inputs[{i}]");
                    match v {
                        Value::Table(t) => {
                            let input = read_input(&mut c, t, &path, &inputs);
                            inputs.push(input);
                        }
                        _ => c.err(&path, "expected a table"),
                    }
                }
                inputs
            }
        };

        // The UDP outputs' targets, for the checks across sections below.
        let mut targets = Vec::new();
        let (outputs, output_from) = match c.array(&root, "", "outputs") {
            None => {
                for (i, o) in defaults.outputs.iter().enumerate() {
                    if let Some(addr) = o.target() {
                        targets.push(checks::Target {
                            path: format!("outputs[{i}].target"),
                            addr,
                            allow_multicast: false,
                        });
                    }
                }
                (defaults.outputs, defaults.output_from)
            }
            Some(list) => {
                let (mut outputs, mut output_from) = (Vec::new(), Vec::new());
                for (i, v) in list.iter().enumerate() {
                    let path = format!("outputs[{i}]");
                    let Value::Table(t) = v else {
                        c.err(&path, "expected a table");
                        continue;
                    };
                    let kind = c.required(t, &path, "type");
                    output_from.push(read_from(&mut c, t, &path, &inputs));
                    if let Some(kind) = kind {
                        outputs.push(read_output(&mut c, t, &path, kind, &mut targets));
                    }
                }
                (outputs, output_from)
            }
        };
        check_sockets(&mut c, &inputs, &control, &targets);
        if c.errors.is_empty() {
            Ok(Config {
                pipeline,
                limits,
                control,
                web,
                inputs,
                outputs,
                output_from,
            })
        } else {
            Err(ConfigErrors(c.errors))
        }
    }
}

/// `[pipeline]`.
fn read_pipeline(c: &mut Ctx, p: &Table) -> PipelineSection {
    let path = "pipeline";
    c.known(
        p,
        path,
        &[
            "rule",
            "window",
            "lookahead",
            "filter",
            "speed",
            "min_rise",
            "rise_frac",
            "min_gap",
            "settle",
            "grid_fps",
            "on",
            "ease",
            "delay",
            "parts",
            "part_keys",
        ],
    );
    let d = PipelineSection::default();
    let rule = c.choice(p, path, "rule", d.keys.rule);
    let filter = c.choice(p, path, "filter", d.keys.filter);
    if filter == FilterKind::Centered {
        c.err(
            "pipeline.filter",
            format!(
                "{:?} looks ahead; live filters must be causal ({:?} or {:?})",
                word(&filter),
                word(&FilterKind::Causal),
                word(&FilterKind::Butter)
            ),
        );
    }
    let keys = KeyParams {
        rule,
        window: Some(c.span(p, path, "window", d.keys.window_or_default())),
        lookahead: Some(c.span(p, path, "lookahead", d.keys.lookahead_or_default())),
        filter,
        speed: c.choice(p, path, "speed", d.keys.speed),
        min_rise: c.num(p, path, "min_rise", d.keys.min_rise, 0.0, 1e6),
        rise_frac: c.checked(p, path, "rise_frac", d.keys.rise_frac, settings::rise_frac),
        min_gap: c.span(p, path, "min_gap", d.keys.min_gap),
        settle: c.bool(p, path, "settle", d.keys.settle),
        ..d.keys
    };
    let delay_ms = match c.span(p, path, "delay", Span::Millis(d.delay_ms)) {
        Span::Millis(ms) => ms,
        Span::Frames(_) => {
            c.err(
                "pipeline.delay",
                "give the output delay as a duration (\"250ms\")",
            );
            d.delay_ms
        }
    };
    // "" (the default) is one part, the whole body.
    let parts = c.str(p, path, "parts", "");
    let pipeline = PipelineSection {
        part_keys: c.choice(p, path, "part_keys", d.part_keys),
        grid_fps: c.num(
            p,
            path,
            "grid_fps",
            d.grid_fps,
            *settings::GRID_FPS_RANGE.start(),
            *settings::GRID_FPS_RANGE.end(),
        ),
        on: c.checked(p, path, "on", d.on, settings::exposure),
        ease: c.checked(p, path, "ease", d.ease, settings::ease),
        delay_ms,
        parts: (!parts.is_empty()).then(|| PathBuf::from(parts)),
        keys,
    };
    if let Some(need) = pipeline.min_delay_ms() {
        if pipeline.delay_ms < need.0 {
            c.err(
                "pipeline.delay",
                format!("{}ms is less than {}", pipeline.delay_ms, need.1),
            );
        }
    }
    pipeline
}

/// `[limits]`.
fn read_limits(c: &mut Ctx, l: &Table) -> Limits {
    let path = "limits";
    c.known(
        l,
        path,
        &[
            "max_streams",
            "max_streams_per_address",
            "idle_timeout",
            "max_joints",
            "max_datagram",
            "max_messages",
            "queue",
            "max_values_per_s",
        ],
    );
    let d = Limits::default();
    let count = |c: &mut Ctx, key: &str, default: usize, lo: f64, hi: f64| {
        c.num(l, path, key, default as f64, lo, hi) as usize
    };
    let idle = c.span(l, path, "idle_timeout", Span::Millis(d.idle_timeout_ms));
    let max_streams = count(c, "max_streams", d.max_streams, 1.0, 100_000.0);
    Limits {
        max_streams,
        // Unless told, no limit per address but the table's own.
        max_streams_per_address: count(c, "max_streams_per_address", max_streams, 1.0, 100_000.0),
        idle_timeout_ms: match idle {
            Span::Millis(ms) if ms > 0.0 => ms,
            _ => {
                c.err(
                    "limits.idle_timeout",
                    "expected a positive duration (\"2s\")",
                );
                d.idle_timeout_ms
            }
        },
        max_joints: count(c, "max_joints", d.max_joints, 1.0, 4096.0),
        max_datagram: count(c, "max_datagram", d.max_datagram, 512.0, 65536.0),
        max_messages: count(c, "max_messages", d.max_messages, 1.0, 1e6),
        queue: count(c, "queue", d.queue, 1.0, 1e7),
        max_values_per_s: c.num(l, path, "max_values_per_s", d.max_values_per_s, 1e3, 1e9),
    }
}

/// `[control]`.
fn read_control(c: &mut Ctx, t: &Table) -> Control {
    let path = "control";
    c.known(t, path, &["enabled", "bind", "allow"]);
    let d = Control::default();
    Control {
        enabled: c.bool(t, path, "enabled", d.enabled),
        bind: c.addr(t, path, "bind", d.bind),
        allow: c.ips(t, path, "allow"),
    }
}

/// `[web]`.
fn read_web(c: &mut Ctx, t: &Table) -> Web {
    let path = "web";
    c.known(
        t,
        path,
        &[
            "enabled",
            "bind",
            "max_pages",
            "max_connections",
            "header_timeout",
            "idle_timeout",
            "allowed_hosts",
        ],
    );
    let d = Web::default();
    let mut allowed_hosts = Vec::new();
    if let Some(a) = c.array(t, path, "allowed_hosts") {
        for (k, x) in a.iter().enumerate() {
            match x.as_str().filter(|h| host_name_ok(h)) {
                Some(h) => allowed_hosts.push(h.to_string()),
                None => c.err(
                    &format!("web.allowed_hosts[{k}]"),
                    format!("expected a host name or name:port (\"stage-pc.local\"), found {x}"),
                ),
            }
        }
    }
    let timeout = |c: &mut Ctx, key: &str, default_ms: f64| match c.span(
        t,
        path,
        key,
        Span::Millis(default_ms),
    ) {
        Span::Millis(ms) if (100.0..=3_600_000.0).contains(&ms) => ms,
        _ => {
            c.err(
                &join(path, key),
                "expected a duration from 100ms to 1h (\"5s\")",
            );
            default_ms
        }
    };
    Web {
        enabled: c.bool(t, path, "enabled", d.enabled),
        bind: c.addr(t, path, "bind", d.bind),
        max_pages: c.num(t, path, "max_pages", d.max_pages as f64, 1.0, 1024.0) as usize,
        max_connections: c.num(
            t,
            path,
            "max_connections",
            d.max_connections as f64,
            2.0,
            4096.0,
        ) as usize,
        header_timeout_ms: timeout(c, "header_timeout", d.header_timeout_ms),
        idle_timeout_ms: timeout(c, "idle_timeout", d.idle_timeout_ms),
        allowed_hosts,
    }
}

/// One `[[inputs]]` table (`path`: `inputs[i]`), after the `earlier` ones.
fn read_input(c: &mut Ctx, t: &Table, path: &str, earlier: &[Input]) -> Input {
    c.known(
        t,
        path,
        &[
            "type",
            "bind",
            "allow",
            "name",
            "workers",
            "receive_buffer_kib",
            "skeleton",
            "bones",
        ],
    );
    // "" (the default) is unnamed.
    let name = c.str(t, path, "name", "").to_string();
    let name = (!name.is_empty()).then_some(name);
    if name
        .as_ref()
        .is_some_and(|n| earlier.iter().any(|x| x.name.as_ref() == Some(n)))
    {
        c.err(
            &join(path, "name"),
            format!("{name:?} names another input too"),
        );
    }
    // A missing or unknown type is an error; the rest is read as VMC's, for its errors.
    let kind = c.required(t, path, "type").unwrap_or(InputKind::Vmc);
    let d = Input::new(kind);
    let bind = c.addr(t, path, "bind", d.bind);
    let allow = c.ips(t, path, "allow");
    let workers = c.num(
        t,
        path,
        "workers",
        d.workers as f64,
        0.0,
        MAX_WORKERS as f64,
    ) as usize;
    if kind == InputKind::KomaOsc && workers > 1 {
        c.err(
            &join(path, "workers"),
            "a koma input takes one worker (its streams are named by stream id, not by sender address)",
        );
    }
    let receive_buffer = c.num(
        t,
        path,
        "receive_buffer_kib",
        (d.receive_buffer >> 10) as f64,
        64.0,
        (1 << 20) as f64,
    ) as usize
        * 1024;
    // "" (the default) is none.
    let skeleton = c.str(t, path, "skeleton", "").to_string();
    if !skeleton.is_empty() && kind == InputKind::KomaOsc {
        c.err(
            &join(path, "skeleton"),
            "a koma input's streams carry their own hierarchy (/koma/skeleton): for VMC inputs only",
        );
    }
    let bones = read_bones(c, t, path, kind, !skeleton.is_empty());
    Input {
        name,
        bind,
        allow,
        workers,
        receive_buffer,
        skeleton: (!skeleton.is_empty()).then(|| skeleton.into()),
        bones,
        ..d
    }
}

/// An input's `bones` table (sender's bone name → name), checked: VMC inputs only, names
/// of at most [`crate::protocol::vmc::MAX_NAME_BYTES`], no two bones renamed alike, and —
/// unless a `skeleton` file names the hierarchy — every new name a HumanBodyBones name
/// (a near miss says which one was meant).
fn read_bones(
    c: &mut Ctx,
    t: &Table,
    path: &str,
    kind: InputKind,
    has_skeleton: bool,
) -> std::collections::BTreeMap<String, String> {
    use crate::protocol::vmc::{HUMANOID, MAX_NAME_BYTES};
    let mut bones = std::collections::BTreeMap::new();
    let Some(table) = c.table(t, path, "bones") else {
        return bones;
    };
    let key = join(path, "bones");
    if kind == InputKind::KomaOsc {
        c.err(
            &key,
            "a koma input's streams name their own joints (/koma/skeleton): for VMC inputs only",
        );
        return bones;
    }
    let mut taken: std::collections::BTreeMap<&str, &str> = Default::default();
    for (from, to) in table {
        let k = format!("{key}.{from:?}");
        let Some(to) = to.as_str() else {
            c.err(
                &k,
                format!("expected a bone name (a string), found {}", to.type_str()),
            );
            continue;
        };
        if from.is_empty() || to.is_empty() {
            c.err(&k, "a bone name cannot be empty");
            continue;
        }
        if from.len() > MAX_NAME_BYTES || to.len() > MAX_NAME_BYTES {
            c.err(&k, format!("a bone name is at most {MAX_NAME_BYTES} bytes"));
            continue;
        }
        if let Some(other) = taken.insert(to, from) {
            c.err(&k, format!("{other:?} is renamed {to:?} too"));
            continue;
        }
        if !has_skeleton && !HUMANOID.iter().any(|(n, _)| *n == to) {
            let near = HUMANOID
                .iter()
                .map(|&(n, _)| {
                    (
                        strsim::jaro_winkler(&to.to_lowercase(), &n.to_lowercase()),
                        n,
                    )
                })
                .filter(|(sim, _)| *sim >= 0.8)
                .max_by(|a, b| a.0.total_cmp(&b.0))
                .map_or(String::new(), |(_, n)| format!(" (did you mean {n:?}?)"));
            c.err(
                &k,
                format!(
                    "{to:?} is not a HumanBodyBones name{near}; to rename into another hierarchy, name it with `skeleton = \"file.bvh\"`"
                ),
            );
            continue;
        }
        bones.insert(from.clone(), to.to_string());
    }
    bones
}

/// An output's `from`: the names of the inputs whose streams it takes (none: every input).
fn read_from(c: &mut Ctx, t: &Table, path: &str, inputs: &[Input]) -> Vec<String> {
    let mut from = Vec::new();
    match t.get("from") {
        None => {}
        Some(Value::String(n)) => from.push(n.clone()),
        Some(Value::Array(a)) => {
            for (k, x) in a.iter().enumerate() {
                match x.as_str() {
                    Some(n) => from.push(n.to_string()),
                    None => c.err(&format!("{path}.from[{k}]"), "expected an input's name"),
                }
            }
        }
        Some(_) => c.err(
            &join(path, "from"),
            "expected an input's name or a list of them",
        ),
    }
    for n in &from {
        if !inputs.iter().any(|x| x.name.as_ref() == Some(n)) {
            c.err(&join(path, "from"), format!("no input is named {n:?}"));
        }
    }
    from
}

/// One `[[outputs]]` table of `kind` (`path`: `outputs[i]`); a UDP output's target joins
/// `targets`.
fn read_output(
    c: &mut Ctx,
    t: &Table,
    path: &str,
    kind: SinkKind,
    targets: &mut Vec<checks::Target>,
) -> Sink {
    let sink = match Sink::new(kind) {
        Sink::Vmc {
            target,
            bundle_bytes,
            send,
            passthrough,
        } => {
            c.known(
                t,
                path,
                &[
                    "type",
                    "target",
                    "bundle_bytes",
                    "send",
                    "passthrough",
                    "from",
                    "allow_multicast",
                ],
            );
            Sink::Vmc {
                target: c.addr(t, path, "target", target),
                bundle_bytes: c.num(t, path, "bundle_bytes", bundle_bytes as f64, 0.0, 65000.0)
                    as usize,
                send: c.choice(t, path, "send", send),
                passthrough: match t.get("passthrough") {
                    Some(Value::Boolean(true)) => Passthrough::Sync,
                    Some(Value::Boolean(false)) => Passthrough::Off,
                    _ => c.choice(t, path, "passthrough", passthrough),
                },
            }
        }
        Sink::Events { target } => {
            c.known(t, path, &["type", "target", "from", "allow_multicast"]);
            Sink::Events {
                target: c.addr(t, path, "target", target),
            }
        }
        Sink::Bvh { dir, raw, limited } => {
            c.known(t, path, &["type", "dir", "raw", "limited", "from"]);
            let dir = PathBuf::from(c.str(t, path, "dir", &dir.to_string_lossy()));
            if let Some(why) = checks::refused_dir(&dir) {
                c.err(&join(path, "dir"), why);
            }
            let raw = c.bool(t, path, "raw", raw);
            let limited = c.bool(t, path, "limited", limited);
            if !raw && !limited {
                c.err(
                    &join(path, "raw"),
                    "a bvh output records raw input, limited output or both",
                );
            }
            Sink::Bvh { dir, raw, limited }
        }
        Sink::Jsonl { path: file } => {
            c.known(t, path, &["type", "path", "from"]);
            Sink::Jsonl {
                path: c.str(t, path, "path", &file).to_string(),
            }
        }
    };
    if let Some(addr) = sink.target() {
        targets.push(checks::Target {
            path: join(path, "target"),
            addr,
            allow_multicast: c.bool(t, path, "allow_multicast", false),
        });
    }
    sink
}

/// Two sockets on one port, outputs aimed at the daemon's own inputs, and targets that cannot
/// or should not be sent to (see [`checks`]).
fn check_sockets(c: &mut Ctx, inputs: &[Input], control: &Control, targets: &[checks::Target]) {
    let mut binds: Vec<(String, SocketAddr)> = inputs
        .iter()
        .enumerate()
        .map(|(i, x)| (format!("inputs[{i}].bind"), x.bind))
        .collect();
    if control.enabled {
        binds.push(("control.bind".into(), control.bind));
    }
    for (k, (key, bind)) in binds.iter().enumerate() {
        if let Some((other, _)) = binds[..k]
            .iter()
            .find(|(_, b)| checks::binds_overlap(*b, *bind))
        {
            c.err(
                key,
                format!("{bind} is {other}'s port too (two sockets cannot share a port)"),
            );
        }
    }
    let local = checks::local_addresses();
    for t in targets {
        if let Some(why) = checks::refused_target(t) {
            c.err(&t.path, why);
        }
        if let Some((i, x)) = inputs
            .iter()
            .enumerate()
            .find(|(_, x)| checks::reaches(t.addr, x.bind, &local))
        {
            c.err(
                &t.path,
                format!(
                    "{} is inputs[{i}] ({}) of this daemon: its output would come back in as a stream of its own, forever",
                    t.addr, x.bind
                ),
            );
        }
    }
}

/// A `[web] allowed_hosts` entry: a DNS name (letters, digits, `-`, `.`), optionally with
/// `:port`; no scheme, path or blank.
fn host_name_ok(h: &str) -> bool {
    let (name, port) = match h.rsplit_once(':') {
        Some((n, p)) => (n, Some(p)),
        None => (h, None),
    };
    !name.is_empty()
        && name.len() <= 253
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'.')
        && port.is_none_or(|p| p.parse::<u16>().is_ok_and(|p| p > 0) && !p.starts_with('+'))
}
