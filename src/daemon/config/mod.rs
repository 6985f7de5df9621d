//! The daemon's configuration: typed sections, the documented default (`config/koma.toml`,
//! embedded), and validation that reports every error at once, each naming its key.
//!
//! Owns: TOML → [`Config`]. Checked as a whole before anything starts: unknown keys, wrong
//! types, bad addresses, out-of-range values, and an output delay too small for the filter
//! and lookahead are all collected, then reported together.

pub(crate) mod checks;
mod reader;

pub(crate) use reader::resolve;

use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;

use serde::Serialize;
use toml::Value;

use crate::daemon::config::reader::{join, line_column, Ctx, Table};

use crate::core::detect::Rule;
use crate::core::keys::KeyParams;
use crate::core::pipeline::{PartKeySource, PartsFile, PipelineConfig};
use crate::core::settings::{self, ports};
use crate::core::signal::{FilterKind, FilterSpec, Span, SpeedKind};

/// The most receive workers an input may ask for.
pub const MAX_WORKERS: usize = 64;

/// The default configuration, as shipped in `config/koma.toml`.
pub const DEFAULT_TOML: &str = include_str!("../../../config/koma.toml");

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Config {
    pub pipeline: PipelineSection,
    pub limits: Limits,
    pub control: Control,
    pub web: Web,
    pub inputs: Vec<Input>,
    pub outputs: Vec<Sink>,
    /// Routing: `outputs[i]` takes the streams of the inputs named in `output_from[i]`
    /// (`from = "name"` or a list in the TOML); missing or empty = every input.
    pub output_from: Vec<Vec<String>>,
}

impl Config {
    /// Whether output `o` takes the streams of input `i`.
    pub fn routes(&self, o: usize, i: usize) -> bool {
        let from = self.output_from.get(o).map_or(&[][..], |v| &v[..]);
        from.is_empty()
            || self
                .inputs
                .get(i)
                .and_then(|x| x.name.as_ref())
                .is_some_and(|n| from.contains(n))
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PipelineSection {
    pub keys: KeyParams,
    /// Where the parts' keys come from (stops, or the joints' keys).
    pub part_keys: PartKeySource,
    pub grid_fps: f64,
    pub on: u32,
    pub ease: f64,
    pub delay_ms: f64,
    pub parts: Option<PathBuf>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Limits {
    pub max_streams: usize,
    /// Streams one sender address (IP) may hold at once (default: `max_streams`).
    pub max_streams_per_address: usize,
    pub idle_timeout_ms: f64,
    pub max_joints: usize,
    pub max_datagram: usize,
    pub max_messages: usize,
    pub queue: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Control {
    pub enabled: bool,
    pub bind: SocketAddr,
    /// Senders besides loopback ones whose `/koma/set/*` is applied (IP addresses).
    pub allow: Vec<IpAddr>,
}

/// The previs page (`[web]`): a read-only browser view of the streams, served over HTTP and
/// a WebSocket (see [`web`](crate::daemon::previs::server)).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Web {
    pub enabled: bool,
    /// TCP address of the page (loopback by default, like the control port).
    pub bind: SocketAddr,
    /// Pages (WebSockets) open at once.
    pub max_pages: usize,
    /// Connections open at once, pages included (lowered at start so that the recordings
    /// keep their descriptors under `RLIMIT_NOFILE`).
    pub max_connections: usize,
    /// A request's head must arrive within this, ms.
    pub header_timeout_ms: f64,
    /// A connection with nothing moving either way this long is closed, ms.
    pub idle_timeout_ms: f64,
    /// Host names (`name` or `name:port`) a request's `Host` may give besides loopback and
    /// the bound address: for a page bound beyond loopback and opened by name.
    pub allowed_hosts: Vec<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum InputKind {
    Vmc,
    /// koma's own OSC messages ([`koma_osc`](crate::protocol::koma_osc)); `"koma"` in TOML.
    #[serde(rename = "koma")]
    KomaOsc,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Input {
    /// A name outputs can route from (`from = "name"`).
    pub name: Option<String>,
    pub kind: InputKind,
    pub bind: SocketAddr,
    pub allow: Vec<IpAddr>,
    /// Sockets (`SO_REUSEPORT`) and tasks receiving this input; 0 = one per core. The kernel
    /// keeps each sender on one socket, so a VMC stream (named by its sender's address) stays
    /// whole on one worker. koma inputs take one.
    pub workers: usize,
    /// The kernel's receive buffer per worker socket, bytes (`receive_buffer_kib`): what
    /// absorbs a burst (many performers starting together, a worker preempted) while the
    /// workers catch up. A cap, used only while datagrams wait.
    pub receive_buffer: usize,
    /// VMC inputs: a BVH file whose hierarchy the streams' bones are put in, by name, when
    /// they are not Unity's HumanBodyBones (`skeleton = "file.bvh"`, relative to the
    /// configuration's folder); read by [`Input::load_skeleton`].
    pub skeleton: Option<std::path::PathBuf>,
    /// That file's joints as (name, parent name), once read.
    #[serde(skip)]
    pub hierarchy: Option<std::sync::Arc<crate::protocol::vmc::NamedHierarchy>>,
}

impl Input {
    /// Reads the input's `skeleton` file (a relative path from `base`), if it names one: its
    /// joints' names and parents become the hierarchy of the input's VMC streams. An error
    /// names the key and the file.
    pub fn load_skeleton(&mut self, base: &std::path::Path, key: &str) -> anyhow::Result<()> {
        let Some(p) = &self.skeleton else {
            return Ok(());
        };
        let p = if p.is_relative() {
            base.join(p)
        } else {
            p.clone()
        };
        let m = crate::bvh::read_file(&p).map_err(|e| anyhow::anyhow!("{key}.skeleton: {e}"))?;
        let sk = &m.skeleton;
        let table = sk
            .joints
            .iter()
            .map(|j| (j.name.clone(), j.parent.map(|q| sk.joints[q].name.clone())))
            .collect();
        self.skeleton = Some(p);
        self.hierarchy = Some(std::sync::Arc::new(table));
        Ok(())
    }
}

/// The default receive buffer per worker socket: 64 MiB. Linux books twice what is asked and
/// ~8.4 KiB for each 4 KiB datagram, so a socket holds ~15,000 of them: 0.3 s of a thousand
/// performers at 100 Hz over two workers, what their start together (each stream's warm-up
/// frames through the pipeline at once) takes to catch up on two cores. A frame that waited
/// less than the delay (0.75 s by default) is not late: drawings are due on the stream's
/// clock (its frames' earliest arrivals) plus the delay.
pub const RECEIVE_BUFFER: usize = 64 << 20;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum SendMode {
    Change,
    EveryFrame,
}

/// What a VMC output does with the sender's other traffic (blend shapes, cameras, …).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Passthrough {
    /// Not forwarded.
    Off,
    /// Forwarded D after it arrived, in step with the bones (the face stays with the body).
    Sync,
    /// Forwarded at once (ahead of the bones by D).
    Immediate,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum Sink {
    /// Held poses as VMC.
    Vmc {
        target: SocketAddr,
        bundle_bytes: usize,
        send: SendMode,
        passthrough: Passthrough,
    },
    /// `/koma/drawing` and `/koma/key` events.
    Events { target: SocketAddr },
    /// BVH recordings of each stream: raw input and/or limited output.
    Bvh {
        dir: PathBuf,
        raw: bool,
        limited: bool,
    },
    /// JSON lines of events, to a file or `-` (stdout).
    Jsonl { path: String },
}

/// As the TOML says it: `vmc`, `koma`.
impl std::fmt::Display for InputKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            InputKind::Vmc => "vmc",
            InputKind::KomaOsc => "koma",
        })
    }
}

/// As the TOML says it: `change`, `every-frame`.
impl std::fmt::Display for SendMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            SendMode::Change => "change",
            SendMode::EveryFrame => "every-frame",
        })
    }
}

/// As the TOML says it: `off`, `sync`, `immediate`.
impl std::fmt::Display for Passthrough {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Passthrough::Off => "off",
            Passthrough::Sync => "sync",
            Passthrough::Immediate => "immediate",
        })
    }
}

/// One line for the log, in the TOML's words: `vmc to 127.0.0.1:39539 (send = every-frame, …)`.
impl std::fmt::Display for Sink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Sink::Vmc {
                target,
                bundle_bytes,
                send,
                passthrough,
            } => write!(
                f,
                "vmc to {target} (send = {send}, bundle_bytes = {bundle_bytes}, passthrough = {passthrough})"
            ),
            Sink::Events { target } => write!(f, "events to {target}"),
            Sink::Bvh { dir, raw, limited } => write!(
                f,
                "bvh in {} (raw = {raw}, limited = {limited})",
                dir.display()
            ),
            Sink::Jsonl { path } => write!(f, "jsonl to {path}"),
        }
    }
}

/// Every problem found, each `key: message`.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigErrors(pub Vec<String>);

impl std::fmt::Display for ConfigErrors {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} error{} in the configuration:",
            self.0.len(),
            if self.0.len() == 1 { "" } else { "s" }
        )?;
        for e in &self.0 {
            write!(f, "\n  {e}")?;
        }
        Ok(())
    }
}

impl std::error::Error for ConfigErrors {}

impl Config {
    /// The shipped default.
    pub fn default_config() -> Config {
        Config::from_toml(DEFAULT_TOML).expect("the shipped default configuration is valid")
    }

    /// Parses and validates; every error is reported.
    pub fn from_toml(text: &str) -> Result<Config, ConfigErrors> {
        let root: Table = toml::from_str(text).map_err(|e| {
            let at = e.span().map(|s| line_column(text, s.start));
            ConfigErrors(vec![match at {
                Some((line, col)) => format!("line {line}, column {col}: {}", e.message()),
                None => format!("syntax: {}", e.message()),
            }])
        })?;
        let defaults: Table = toml::from_str(DEFAULT_TOML).expect("valid default");
        let mut c = Ctx { errors: Vec::new() };
        c.known(
            &root,
            "",
            &["pipeline", "limits", "control", "web", "inputs", "outputs"],
        );

        let empty = Table::new();
        let p = c.table(&root, "", "pipeline").unwrap_or(&empty);
        c.known(
            p,
            "pipeline",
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
        let path = "pipeline";
        let d = KeyParams::default();
        let rule = c.choice(
            p,
            path,
            "rule",
            Rule::Koma,
            &[("koma", Rule::Koma), ("paper", Rule::Paper)],
        );
        let filter = c.choice(
            p,
            path,
            "filter",
            FilterKind::Causal,
            &[
                ("causal", FilterKind::Causal),
                ("butter", FilterKind::Butter),
                ("none", FilterKind::None),
                ("centered", FilterKind::Centered),
            ],
        );
        if filter == FilterKind::Centered {
            c.err(
                "pipeline.filter",
                "\"centered\" looks ahead; live filters must be causal (\"causal\" or \"butter\")",
            );
        }
        let keys = KeyParams {
            rule,
            window: Some(c.span(p, path, "window", settings::WINDOW)),
            lookahead: Some(c.span(p, path, "lookahead", settings::LOOKAHEAD)),
            filter,
            speed: c.choice(
                p,
                path,
                "speed",
                SpeedKind::Rotation,
                &[
                    ("rotation", SpeedKind::Rotation),
                    ("position", SpeedKind::Position),
                    ("combined", SpeedKind::Combined),
                ],
            ),
            eps: 0.0,
            min_rise: c.num(p, path, "min_rise", d.min_rise, 0.0, 1e6),
            rise_frac: c.checked(p, path, "rise_frac", d.rise_frac, settings::rise_frac),
            min_gap: c.span(p, path, "min_gap", d.min_gap),
            settle: c.bool(p, path, "settle", true),
            precision: None,
        };
        let delay = c.span(p, path, "delay", Span::Millis(settings::OUTPUT_DELAY_MS));
        let delay_ms = match delay {
            Span::Millis(ms) => ms,
            Span::Frames(_) => {
                c.err(
                    "pipeline.delay",
                    "give the output delay as a duration (\"250ms\")",
                );
                settings::OUTPUT_DELAY_MS
            }
        };
        let parts = c.str(p, path, "parts", "");
        let part_keys = c.choice(
            p,
            path,
            "part_keys",
            PartKeySource::Stops,
            &[
                ("stops", PartKeySource::Stops),
                ("joints", PartKeySource::Joints),
            ],
        );
        let pipeline = PipelineSection {
            part_keys,
            grid_fps: c.num(
                p,
                path,
                "grid_fps",
                settings::GRID_FPS,
                *settings::GRID_FPS_RANGE.start(),
                *settings::GRID_FPS_RANGE.end(),
            ),
            on: c.checked(p, path, "on", settings::EXPOSURE, settings::exposure),
            ease: c.checked(p, path, "ease", settings::EASE, settings::ease),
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

        let l = c.table(&root, "", "limits").unwrap_or(&empty);
        c.known(
            l,
            "limits",
            &[
                "max_streams",
                "max_streams_per_address",
                "idle_timeout",
                "max_joints",
                "max_datagram",
                "max_messages",
                "queue",
            ],
        );
        let idle = c.span(l, "limits", "idle_timeout", Span::Millis(2000.0));
        let max_streams = c.num(l, "limits", "max_streams", 64.0, 1.0, 100_000.0) as usize;
        let limits = Limits {
            max_streams,
            max_streams_per_address: c.num(
                l,
                "limits",
                "max_streams_per_address",
                max_streams as f64,
                1.0,
                100_000.0,
            ) as usize,
            idle_timeout_ms: match idle {
                Span::Millis(ms) if ms > 0.0 => ms,
                _ => {
                    c.err(
                        "limits.idle_timeout",
                        "expected a positive duration (\"2s\")",
                    );
                    2000.0
                }
            },
            max_joints: c.num(l, "limits", "max_joints", 256.0, 1.0, 4096.0) as usize,
            max_datagram: c.num(l, "limits", "max_datagram", 65536.0, 512.0, 65536.0) as usize,
            max_messages: c.num(l, "limits", "max_messages", 4096.0, 1.0, 1e6) as usize,
            queue: c.num(l, "limits", "queue", 4096.0, 1.0, 1e7) as usize,
        };

        let ct = c.table(&root, "", "control").unwrap_or(&empty);
        c.known(ct, "control", &["enabled", "bind", "allow"]);
        let control = Control {
            enabled: c.bool(ct, "control", "enabled", true),
            bind: c.addr(ct, "control", "bind", ports::CONTROL),
            allow: c.ips(ct, "control", "allow"),
        };

        let wt = c.table(&root, "", "web").unwrap_or(&empty);
        c.known(
            wt,
            "web",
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
        let mut allowed_hosts = Vec::new();
        if let Some(a) = c.array(wt, "web", "allowed_hosts") {
            for (k, x) in a.iter().enumerate() {
                match x.as_str().filter(|h| host_name_ok(h)) {
                    Some(h) => allowed_hosts.push(h.to_string()),
                    None => c.err(
                        &format!("web.allowed_hosts[{k}]"),
                        format!(
                            "expected a host name or name:port (\"stage-pc.local\"), found {x}"
                        ),
                    ),
                }
            }
        }
        let mut timeout =
            |key: &str, default_ms: f64| match c.span(wt, "web", key, Span::Millis(default_ms)) {
                Span::Millis(ms) if (100.0..=3_600_000.0).contains(&ms) => ms,
                _ => {
                    c.err(
                        &join("web", key),
                        "expected a duration from 100ms to 1h (\"5s\")",
                    );
                    default_ms
                }
            };
        let header_timeout_ms = timeout("header_timeout", 5000.0);
        let idle_timeout_ms = timeout("idle_timeout", 30_000.0);
        let web = Web {
            enabled: c.bool(wt, "web", "enabled", true),
            bind: c.addr(wt, "web", "bind", ports::WEB),
            max_pages: c.num(wt, "web", "max_pages", 8.0, 1.0, 1024.0) as usize,
            max_connections: c.num(wt, "web", "max_connections", 32.0, 2.0, 4096.0) as usize,
            header_timeout_ms,
            idle_timeout_ms,
            allowed_hosts,
        };

        let inputs_v = match c.array(&root, "", "inputs") {
            Some(a) => a.clone(),
            None => defaults["inputs"].as_array().cloned().unwrap_or_default(),
        };
        let mut inputs = Vec::new();
        for (i, v) in inputs_v.iter().enumerate() {
            let path = format!("inputs[{i}]");
            let Value::Table(t) = v else {
                c.err(&path, "expected a table");
                continue;
            };
            c.known(
                t,
                &path,
                &[
                    "type",
                    "bind",
                    "allow",
                    "name",
                    "workers",
                    "receive_buffer_kib",
                    "skeleton",
                ],
            );
            let name = c.str(t, &path, "name", "").to_string();
            let name = (!name.is_empty()).then_some(name);
            if name
                .as_ref()
                .is_some_and(|n| inputs.iter().any(|x: &Input| x.name.as_ref() == Some(n)))
            {
                c.err(
                    &join(&path, "name"),
                    format!("{name:?} names another input too"),
                );
            }
            let kind = c.choice(
                t,
                &path,
                "type",
                InputKind::Vmc,
                &[("vmc", InputKind::Vmc), ("koma", InputKind::KomaOsc)],
            );
            if !t.contains_key("type") {
                c.err(&join(&path, "type"), "missing (\"vmc\" or \"koma\")");
            }
            let default_bind = if kind == InputKind::Vmc {
                ports::VMC_INPUT
            } else {
                ports::KOMA_INPUT
            };
            let bind = c.addr(t, &path, "bind", default_bind);
            let allow = c.ips(t, &path, "allow");
            let workers = c.num(t, &path, "workers", 0.0, 0.0, MAX_WORKERS as f64) as usize;
            if kind == InputKind::KomaOsc && workers > 1 {
                c.err(
                    &join(&path, "workers"),
                    "a koma input takes one worker (its streams are named by stream id, not by sender address)",
                );
            }
            let receive_buffer = c.num(
                t,
                &path,
                "receive_buffer_kib",
                (RECEIVE_BUFFER >> 10) as f64,
                64.0,
                (1 << 20) as f64,
            ) as usize
                * 1024;
            let skeleton = c.str(t, &path, "skeleton", "").to_string();
            if !skeleton.is_empty() && kind == InputKind::KomaOsc {
                c.err(
                    &join(&path, "skeleton"),
                    "a koma input's streams carry their own hierarchy (/koma/skeleton): for VMC inputs only",
                );
            }
            inputs.push(Input {
                name,
                kind,
                bind,
                allow,
                workers,
                receive_buffer,
                skeleton: (!skeleton.is_empty()).then(|| skeleton.into()),
                hierarchy: None,
            });
        }

        let outputs_v = match c.array(&root, "", "outputs") {
            Some(a) => a.clone(),
            None => defaults["outputs"].as_array().cloned().unwrap_or_default(),
        };
        let mut outputs = Vec::new();
        let mut output_from = Vec::new();
        // The UDP outputs' targets, for the checks across sections below.
        let mut targets = Vec::new();
        for (i, v) in outputs_v.iter().enumerate() {
            let path = format!("outputs[{i}]");
            let Value::Table(t) = v else {
                c.err(&path, "expected a table");
                continue;
            };
            let kind = c.str(t, &path, "type", "").to_string();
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
                    &join(&path, "from"),
                    "expected an input's name or a list of them",
                ),
            }
            for n in &from {
                if !inputs.iter().any(|x| x.name.as_ref() == Some(n)) {
                    c.err(&join(&path, "from"), format!("no input is named {n:?}"));
                }
            }
            output_from.push(from);
            match kind.as_str() {
                "vmc" => {
                    c.known(
                        t,
                        &path,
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
                    let target = c.addr(t, &path, "target", ports::VMC_RECEIVER);
                    targets.push(checks::Target {
                        path: join(&path, "target"),
                        addr: target,
                        allow_multicast: c.bool(t, &path, "allow_multicast", false),
                    });
                    outputs.push(Sink::Vmc {
                        target,
                        bundle_bytes: c.num(
                            t,
                            &path,
                            "bundle_bytes",
                            settings::BUNDLE_BYTES as f64,
                            0.0,
                            65000.0,
                        ) as usize,
                        send: c.choice(
                            t,
                            &path,
                            "send",
                            SendMode::EveryFrame,
                            &[
                                ("change", SendMode::Change),
                                ("every-frame", SendMode::EveryFrame),
                            ],
                        ),
                        passthrough: match t.get("passthrough") {
                            None | Some(Value::Boolean(true)) => Passthrough::Sync,
                            Some(Value::Boolean(false)) => Passthrough::Off,
                            Some(_) => c.choice(
                                t,
                                &path,
                                "passthrough",
                                Passthrough::Sync,
                                &[
                                    ("sync", Passthrough::Sync),
                                    ("immediate", Passthrough::Immediate),
                                    ("off", Passthrough::Off),
                                ],
                            ),
                        },
                    });
                }
                "events" => {
                    c.known(t, &path, &["type", "target", "from", "allow_multicast"]);
                    let target = c.addr(t, &path, "target", ports::EVENTS);
                    targets.push(checks::Target {
                        path: join(&path, "target"),
                        addr: target,
                        allow_multicast: c.bool(t, &path, "allow_multicast", false),
                    });
                    outputs.push(Sink::Events { target });
                }
                "bvh" => {
                    c.known(t, &path, &["type", "dir", "raw", "limited", "from"]);
                    let dir = PathBuf::from(c.str(t, &path, "dir", "koma-recordings"));
                    if let Some(why) = checks::refused_dir(&dir) {
                        c.err(&join(&path, "dir"), why);
                    }
                    let raw = c.bool(t, &path, "raw", true);
                    let limited = c.bool(t, &path, "limited", true);
                    if !raw && !limited {
                        c.err(
                            &join(&path, "raw"),
                            "a bvh output records raw input, limited output or both",
                        );
                    }
                    outputs.push(Sink::Bvh { dir, raw, limited });
                }
                "jsonl" => {
                    c.known(t, &path, &["type", "path", "from"]);
                    outputs.push(Sink::Jsonl {
                        path: c.str(t, &path, "path", "-").to_string(),
                    });
                }
                "" => c.err(
                    &join(&path, "type"),
                    "missing (\"vmc\", \"events\", \"bvh\" or \"jsonl\")",
                ),
                other => c.err(
                    &join(&path, "type"),
                    format!("expected vmc, events, bvh or jsonl, found {other:?}"),
                ),
            }
        }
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

/// What a stream at one capture rate runs at, live ([`PipelineSection::per_rate`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RatePlan {
    pub fps: f64,
    /// Its delay, ms: D, or the rate's floor where that is longer (`raised`).
    pub delay_ms: f64,
    pub raised: bool,
    pub stops: crate::core::pipeline::LiveStops,
}

impl RatePlan {
    /// "30 fps: 233.3 ms (raised: this rate needs it), stop lookahead 1 frame (33 ms)".
    pub fn describe(&self) -> String {
        format!(
            "{:.0} fps: {:.1} ms{}, stop lookahead {} frame{} ({:.0} ms)",
            self.fps,
            self.delay_ms,
            if self.raised {
                " (raised: this rate needs it)"
            } else {
                ""
            },
            self.stops.lookahead,
            if self.stops.lookahead == 1 { "" } else { "s" },
            self.stops.lookahead as f64 * 1000.0 / self.fps,
        )
    }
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

impl PipelineSection {
    /// The live pipeline these settings describe (parts, if any, are loaded by the caller).
    pub fn pipeline_config(&self) -> PipelineConfig {
        PipelineConfig {
            keys: self.keys.clone(),
            grid_fps: self.grid_fps,
            on: self.on,
            ease: self.ease,
            output_delay_s: Some(self.delay_ms / 1000.0),
            part_keys: self.part_keys,
            // The core fits the stop finder's scales and lookahead to D at each stream's
            // rate.
            stop_lookahead_s: crate::core::stops::REACH_S,
            ..PipelineConfig::default()
        }
    }

    /// What a stream at each common capture rate runs at with these settings, live: its
    /// delay (D, or the rate's floor where that is longer) and its stop finder (the scales
    /// and lookahead that fit that delay). See [`crate::core::pipeline::live_stops`].
    pub fn per_rate(&self) -> Vec<RatePlan> {
        crate::protocol::vmc::COMMON_RATES
            .iter()
            .map(|&fps| {
                let ft = 1.0 / fps;
                let d = (self.delay_ms / 1000.0)
                    .max(crate::core::pipeline::live_floor_s(ft, self.grid_fps));
                RatePlan {
                    fps,
                    delay_ms: d * 1000.0,
                    raised: d * 1000.0 > self.delay_ms + 1e-6,
                    stops: crate::core::pipeline::live_stops(d, ft, self.grid_fps),
                }
            })
            .collect()
    }

    /// [`pipeline_config`](PipelineSection::pipeline_config) with the parts file, if one is
    /// named, read and checked: what the daemon runs and what `koma check-config` checks.
    pub fn load(&self) -> anyhow::Result<PipelineConfig> {
        let mut pcfg = self.pipeline_config();
        if let Some(p) = &self.parts {
            pcfg.parts = Some(PartsFile::load(p)?);
        }
        Ok(pcfg)
    }

    /// The smallest output delay D that works, in ms, with the sentence saying why.
    /// Part keys from stops: none (`None`): a stream whose rate needs more than D runs at its
    /// rate's floor ([`crate::core::pipeline::live_floor_s`]; see
    /// [`PipelineSection::per_rate`]). From joints'
    /// keys: the filter delay, the lookahead, (koma rule) the key gap, one exposure (joints'
    /// keys within it merge) and one grid frame. Frame-valued settings are converted at
    /// 30 fps, the slowest common capture rate, where frames last longest.
    pub fn min_delay_ms(&self) -> Option<(f64, String)> {
        let grid_ms = 1000.0 / self.grid_fps;
        if self.part_keys == PartKeySource::Stops {
            // Any D: a stream whose rate needs more runs at its own floor (`per_rate`).
            return None;
        }
        let ms = |s: Span| match s {
            Span::Millis(m) => m,
            Span::Frames(n) => n as f64 * 1000.0 / 30.0,
        };
        let window = self.keys.window_or_default();
        let ft = match window {
            Span::Millis(_) => 0.01,
            Span::Frames(_) => 1.0 / 30.0,
        };
        let spec = FilterSpec {
            kind: self.keys.filter,
            window_frames: window.frames(ft, 1),
        };
        let filter_ms = spec.group_delay() * ft * 1000.0;
        let look = ms(self.keys.lookahead_or_default());
        let gap = if self.keys.rule == Rule::Koma {
            ms(self.keys.min_gap)
        } else {
            0.0
        };
        let exposure = self.on as f64 / self.grid_fps * 1000.0;
        let need = filter_ms + look + gap + exposure + grid_ms;
        Some((
            need,
            format!(
                "the filter delay ({filter_ms:.0}ms) plus the lookahead ({look:.0}ms){} plus one exposure ({exposure:.0}ms) plus one grid frame ({grid_ms:.0}ms): at least {need:.0}ms",
                if gap > 0.0 { format!(" plus the minimum key gap ({gap:.0}ms)") } else { String::new() }
            ),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A bind or target may name a host as `koma replay --to` does: `localhost:39541` is
    /// 127.0.0.1:39541; a name that resolves to nothing is an error naming the key.
    #[test]
    fn localhost_binds_and_targets_resolve() {
        let c = Config::from_toml(
            "[[inputs]]\ntype = \"vmc\"\nbind = \"localhost:39641\"\n[[outputs]]\ntype = \"vmc\"\ntarget = \"LOCALHOST:39639\"\n",
        )
        .unwrap();
        assert_eq!(c.inputs[0].bind, "127.0.0.1:39641".parse().unwrap());
        let e =
            Config::from_toml("[[inputs]]\ntype = \"vmc\"\nbind = \"no-such-host.invalid:1\"\n")
                .unwrap_err()
                .to_string();
        assert!(
            e.contains("bind") && e.contains("no-such-host.invalid"),
            "{e}"
        );
    }

    #[test]
    fn the_two_performer_example_routes_each_input_to_its_own_avatar() {
        let c = Config::from_toml(include_str!("../../../config/two-performers.toml")).unwrap();
        assert_eq!(c.inputs.len(), 2);
        // outputs 0 and 1 are the avatars, 2 the events of both.
        assert!(c.routes(0, 0) && !c.routes(0, 1));
        assert!(!c.routes(1, 0) && c.routes(1, 1));
        assert!(c.routes(2, 0) && c.routes(2, 1));
    }

    #[test]
    fn default_is_valid() {
        let c = Config::default_config();
        assert_eq!(c.inputs.len(), 2);
        assert_eq!(c.outputs.len(), 1);
        assert_eq!(c.pipeline.delay_ms, 250.0);
        assert_eq!(c.inputs[0].receive_buffer, RECEIVE_BUFFER);
        // The receive buffer in KiB, within bounds.
        let c =
            Config::from_toml("[[inputs]]\ntype = \"vmc\"\nreceive_buffer_kib = 4096\n").unwrap();
        assert_eq!(c.inputs[0].receive_buffer, 4 << 20);
        let e =
            Config::from_toml("[[inputs]]\ntype = \"vmc\"\nreceive_buffer_kib = 1\n").unwrap_err();
        assert!(
            e.0[0].contains("inputs[0].receive_buffer_kib: expected 64 to"),
            "{:?}",
            e.0
        );
    }

    /// `control.allow` and an input's `allow` are read alike: IP addresses, each entry that
    /// is not one named.
    #[test]
    fn allow_lists_take_ip_addresses_and_name_what_is_not_one() {
        let c = Config::from_toml(
            "[control]\nallow = [\"192.0.2.1\", \"::1\"]\n[[inputs]]\ntype = \"vmc\"\nallow = [\"10.0.0.2\"]\n",
        )
        .unwrap();
        let ip = |s: &str| s.parse::<IpAddr>().unwrap();
        assert_eq!(c.control.allow, vec![ip("192.0.2.1"), ip("::1")]);
        assert_eq!(c.inputs[0].allow, vec![ip("10.0.0.2")]);
        let e = Config::from_toml(
            "[control]\nallow = [\"192.0.2.1\", \"nobody\"]\n[[inputs]]\ntype = \"koma\"\nallow = [3]\n",
        )
        .unwrap_err();
        assert_eq!(
            e.0,
            vec![
                "control.allow[1]: not an IP address: \"nobody\"",
                "inputs[0].allow[0]: not an IP address: 3"
            ]
        );
    }

    /// A misspelt key is named with the key it was probably meant to be.
    #[test]
    fn an_unknown_key_near_a_known_one_says_did_you_mean() {
        let e = Config::from_toml("[pipeline]\ndelya = \"300ms\"\n[limits]\nmax_stream = 4\n")
            .unwrap_err();
        let all = e.0.join("\n");
        assert!(
            all.contains("pipeline.delya: unknown key (did you mean `delay`?"),
            "{all}"
        );
        assert!(
            all.contains("limits.max_stream: unknown key (did you mean `max_streams`?"),
            "{all}"
        );
    }

    #[test]
    fn errors_are_collected_and_named() {
        let e = Config::from_toml(
            r#"
            bogus = 1
            [pipeline]
            delay = 4
            colour = "red"
            [[outputs]]
            type = "vmc"
            [[outputs]]
            type = "vmc"
            target = "localhost:abc"
            "#,
        )
        .unwrap_err();
        let all = e.0.join("\n");
        assert!(all.contains("bogus: unknown key"), "{all}");
        assert!(
            all.contains("pipeline.colour: unknown key (expected"),
            "{all}"
        );
        assert!(
            all.contains("outputs[1].target: not a socket address: \"localhost:abc\""),
            "{all}"
        );
        assert!(
            all.contains("pipeline.delay: give the output delay as a duration"),
            "{all}"
        );
        assert_eq!(e.0.len(), 4, "{all}");
        // Keys from the joints need the filter, lookahead, gap and an exposure.
        let e = Config::from_toml("[pipeline]\npart_keys = \"joints\"\ndelay = \"250ms\"\n")
            .unwrap_err();
        assert!(e.0[0].contains("less than the filter delay"), "{:?}", e.0);
        // Every stream keeps time at its own delay: D, or its rate's floor.
        let c = Config::default_config();
        assert_eq!(c.pipeline.delay_ms, settings::OUTPUT_DELAY_MS);
        for r in c.pipeline.per_rate() {
            assert!(r.stops.on_time, "{}", r.describe());
            assert!(
                r.delay_ms >= c.pipeline.delay_ms && r.delay_ms <= 250.0 + 1e-6,
                "{}",
                r.describe()
            );
            assert_eq!(
                r.raised,
                r.delay_ms > c.pipeline.delay_ms,
                "{}",
                r.describe()
            );
        }
    }
}
