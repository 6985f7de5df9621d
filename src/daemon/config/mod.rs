//! The daemon's configuration: typed sections, their defaults, and validation that reports
//! every error at once, each naming its key.
//!
//! Owns: TOML → [`Config`]. Checked as a whole before anything starts: unknown keys, wrong
//! types, bad addresses, out-of-range values, and an output delay too small for the filter
//! and lookahead are all collected, then reported together.
//!
//! Defaults have one home: [`Config::default`] is built from each section's own default
//! (`Default`, [`Input::new`], [`Sink::new`]), whose values are the constants of
//! [`settings`] and the enums' `#[default]` variants; a key the TOML
//! leaves out takes the same value. `config/koma.toml` ([`DEFAULT_TOML`]) states them for the
//! reader, and the tests hold it, an empty file and [`Config::default`] to one another. A
//! choice is spelt as its enum names it ([`word`]: the TOML, its errors and the log alike).

pub(crate) mod checks;
mod reader;

pub(crate) use reader::resolve;
pub use reader::word;

use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;

use serde::Serialize;
use toml::Value;

use crate::daemon::config::reader::{join, line_column, Ctx, Table};

use crate::core::detect::Rule;
use crate::core::keys::KeyParams;
use crate::core::pipeline::{PartKeySource, PartsFile, PipelineConfig};
use crate::core::settings::{self, ports};
use crate::core::signal::{FilterKind, FilterSpec, Span};

/// The most receive workers an input may ask for.
pub const MAX_WORKERS: usize = 64;

/// The shipped configuration file, `config/koma.toml`: every default stated and explained.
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

/// The default: a VMC input and a koma input on their usual ports, one VMC output to a
/// receiver on its usual port, every section at its default.
impl Default for Config {
    fn default() -> Config {
        Config {
            pipeline: PipelineSection::default(),
            limits: Limits::default(),
            control: Control::default(),
            web: Web::default(),
            inputs: vec![Input::new(InputKind::Vmc), Input::new(InputKind::KomaOsc)],
            outputs: vec![Sink::new(SinkKind::Vmc)],
            output_from: vec![Vec::new()],
        }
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

/// The detection settings' own defaults ([`KeyParams::default`]) with the window and
/// lookahead stated and a causal filter ([`settings::LIVE_FILTER`]); the grid, exposure,
/// spacing and delay of [`settings`]; stops for the parts' keys; one part.
impl Default for PipelineSection {
    fn default() -> PipelineSection {
        PipelineSection {
            keys: KeyParams {
                window: Some(settings::WINDOW),
                lookahead: Some(settings::LOOKAHEAD),
                filter: settings::LIVE_FILTER,
                ..KeyParams::default()
            },
            part_keys: PartKeySource::default(),
            grid_fps: settings::GRID_FPS,
            on: settings::EXPOSURE,
            ease: settings::EASE,
            delay_ms: settings::OUTPUT_DELAY_MS,
            parts: None,
        }
    }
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
    /// Values a second one stream may bring (channels × frame rate): a faster stream is
    /// refused (`streams_too_fast`), which bounds each stream's memory.
    pub max_values_per_s: f64,
}

/// [`settings::limits`]; no limit per address beyond `max_streams`.
impl Default for Limits {
    fn default() -> Limits {
        use settings::limits::*;
        Limits {
            max_streams: MAX_STREAMS,
            max_streams_per_address: MAX_STREAMS,
            idle_timeout_ms: IDLE_TIMEOUT_MS,
            max_joints: MAX_JOINTS,
            max_datagram: MAX_DATAGRAM,
            max_messages: MAX_MESSAGES,
            queue: QUEUE,
            max_values_per_s: MAX_VALUES_PER_S,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Control {
    pub enabled: bool,
    pub bind: SocketAddr,
    /// Senders besides loopback ones whose `/koma/set/*` is applied (IP addresses).
    pub allow: Vec<IpAddr>,
}

/// On, at [`ports::CONTROL`], loopback senders only.
impl Default for Control {
    fn default() -> Control {
        Control {
            enabled: true,
            bind: default_addr(ports::CONTROL),
            allow: Vec::new(),
        }
    }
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

/// On, at [`ports::WEB`], with [`settings::web`]'s bounds; no host names.
impl Default for Web {
    fn default() -> Web {
        use settings::web::*;
        Web {
            enabled: true,
            bind: default_addr(ports::WEB),
            max_pages: MAX_PAGES,
            max_connections: MAX_CONNECTIONS,
            header_timeout_ms: HEADER_TIMEOUT_MS,
            idle_timeout_ms: IDLE_TIMEOUT_MS,
            allowed_hosts: Vec::new(),
        }
    }
}

/// What an input takes (`type`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum InputKind {
    Vmc,
    /// koma's own OSC messages ([`koma_osc`](crate::protocol::koma_osc)); `"koma"` in TOML.
    #[serde(rename = "koma")]
    #[value(name = "koma")]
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
    /// VMC inputs: the sender's bone names renamed (`[inputs.bones]`, sender name → name),
    /// before the stream's hierarchy is chosen: a sender with its own names (a Mixamo rig's
    /// `mixamorig:LeftForeArm`) gets the humanoid hierarchy under HumanBodyBones names, or
    /// the `skeleton` file's. The stream, its outputs and its recordings carry the new names.
    pub bones: std::collections::BTreeMap<String, String>,
}

impl Input {
    /// An input of `kind` with every default: unnamed, on that kind's usual port
    /// ([`ports::VMC_INPUT`], [`ports::KOMA_INPUT`]), open to any sender, with
    /// [`settings::inputs`]' workers and receive buffer, no skeleton file.
    pub fn new(kind: InputKind) -> Input {
        Input {
            name: None,
            kind,
            bind: default_addr(match kind {
                InputKind::Vmc => ports::VMC_INPUT,
                InputKind::KomaOsc => ports::KOMA_INPUT,
            }),
            allow: Vec::new(),
            workers: settings::inputs::WORKERS,
            receive_buffer: settings::inputs::RECEIVE_BUFFER,
            skeleton: None,
            hierarchy: None,
            bones: Default::default(),
        }
    }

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

/// A default address of [`ports`].
fn default_addr(addr: &str) -> SocketAddr {
    addr.parse().expect("the default addresses are IP:port")
}

/// When a VMC output sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum SendMode {
    /// When a drawing changes.
    Change,
    /// The held pose again at the input rate, for receivers that time out.
    #[default]
    EveryFrame,
}

/// What a VMC output does with the sender's other traffic (blend shapes, cameras, …).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Passthrough {
    /// Not forwarded.
    Off,
    /// Forwarded D after it arrived, in step with the bones (the face stays with the body).
    #[default]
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

/// An output's `type`: which [`Sink`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum SinkKind {
    Vmc,
    Events,
    Bvh,
    Jsonl,
}

impl Sink {
    /// An output of `kind` with every default: VMC to [`ports::VMC_RECEIVER`] in bundles of
    /// [`settings::BUNDLE_BYTES`], every frame, pass-through in sync; events to
    /// [`ports::EVENTS`]; raw and limited recordings in [`settings::outputs::RECORDINGS_DIR`];
    /// JSON lines to [`settings::outputs::JSONL_PATH`].
    pub fn new(kind: SinkKind) -> Sink {
        match kind {
            SinkKind::Vmc => Sink::Vmc {
                target: default_addr(ports::VMC_RECEIVER),
                bundle_bytes: settings::BUNDLE_BYTES,
                send: SendMode::default(),
                passthrough: Passthrough::default(),
            },
            SinkKind::Events => Sink::Events {
                target: default_addr(ports::EVENTS),
            },
            SinkKind::Bvh => Sink::Bvh {
                dir: settings::outputs::RECORDINGS_DIR.into(),
                raw: true,
                limited: true,
            },
            SinkKind::Jsonl => Sink::Jsonl {
                path: settings::outputs::JSONL_PATH.into(),
            },
        }
    }

    pub fn kind(&self) -> SinkKind {
        match self {
            Sink::Vmc { .. } => SinkKind::Vmc,
            Sink::Events { .. } => SinkKind::Events,
            Sink::Bvh { .. } => SinkKind::Bvh,
            Sink::Jsonl { .. } => SinkKind::Jsonl,
        }
    }

    /// The UDP address it sends to (VMC and events outputs).
    pub fn target(&self) -> Option<SocketAddr> {
        match self {
            Sink::Vmc { target, .. } | Sink::Events { target } => Some(*target),
            Sink::Bvh { .. } | Sink::Jsonl { .. } => None,
        }
    }
}

/// Each as the TOML spells it ([`word`]): `vmc`, `koma`, `every-frame`, `sync`, `events`, ….
macro_rules! display_as_word {
    ($($t:ty),*) => {$(
        impl std::fmt::Display for $t {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(&word(self))
            }
        }
    )*};
}
display_as_word!(InputKind, SendMode, Passthrough, SinkKind);

/// One line for the log, in the TOML's words: `vmc to 127.0.0.1:39539 (send = every-frame, …)`.
impl std::fmt::Display for Sink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let kind = self.kind();
        match self {
            Sink::Vmc {
                target,
                bundle_bytes,
                send,
                passthrough,
            } => write!(
                f,
                "{kind} to {target} (send = {send}, bundle_bytes = {bundle_bytes}, passthrough = {passthrough})"
            ),
            Sink::Events { target } => write!(f, "{kind} to {target}"),
            Sink::Bvh { dir, raw, limited } => write!(
                f,
                "{kind} in {} (raw = {raw}, limited = {limited})",
                dir.display()
            ),
            Sink::Jsonl { path } => write!(f, "{kind} to {path}"),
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
    /// The default configuration ([`Config::default`]), what `config/koma.toml` states.
    pub fn default_config() -> Config {
        Config::default()
    }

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

    /// Every default has one home: an empty file (or one with only comments) is exactly
    /// the default configuration.
    #[test]
    fn an_empty_file_is_the_default_configuration() {
        assert_eq!(Config::from_toml("").unwrap(), Config::default_config());
        assert_eq!(
            Config::from_toml("# nothing said\n\n").unwrap(),
            Config::default()
        );
        // Each section left empty is its default too.
        let c = Config::from_toml("[pipeline]\n[limits]\n[control]\n[web]\n").unwrap();
        assert_eq!(c, Config::default());
    }

    /// `config/koma.toml` states the defaults: read, it is the default configuration; the
    /// further outputs it shows commented out ("the values shown are their defaults") are,
    /// uncommented, each its kind's default.
    #[test]
    fn the_shipped_file_agrees_with_the_defaults() {
        assert_eq!(Config::from_toml(DEFAULT_TOML).unwrap(), Config::default());
        let tail = &DEFAULT_TOML[DEFAULT_TOML.find("# Further outputs").unwrap()..];
        let shown: String = tail
            .lines()
            .filter_map(|l| l.strip_prefix("# "))
            .filter(|l| {
                *l == "[[outputs]]"
                    || l.split_once(" = ").is_some_and(|(k, _)| {
                        k.bytes().all(|b| b.is_ascii_lowercase() || b == b'_')
                    })
            })
            .map(|l| format!("{l}\n"))
            .collect();
        let c = Config::from_toml(&shown).unwrap_or_else(|e| panic!("{e}\n{shown}"));
        let kinds: Vec<SinkKind> = c.outputs.iter().map(Sink::kind).collect();
        assert_eq!(kinds, [SinkKind::Events, SinkKind::Bvh, SinkKind::Jsonl]);
        for o in &c.outputs {
            assert_eq!(*o, Sink::new(o.kind()), "{shown}");
        }
    }

    /// A choice has one spelling, its enum's: the TOML reads it, errors list it, the log
    /// and the serialized configuration write it.
    #[test]
    fn choices_are_spelt_as_their_enums_name_them() {
        fn same<T: clap::ValueEnum + Serialize>() {
            for v in T::value_variants() {
                let serde = serde_json::to_value(v).unwrap();
                assert_eq!(serde.as_str(), Some(word(v).as_str()));
            }
        }
        same::<Rule>();
        same::<FilterKind>();
        same::<crate::core::signal::SpeedKind>();
        same::<PartKeySource>();
        same::<InputKind>();
        same::<SendMode>();
        same::<Passthrough>();
        same::<SinkKind>();
        assert_eq!(InputKind::KomaOsc.to_string(), "koma");
        assert_eq!(SendMode::EveryFrame.to_string(), "every-frame");
        let e = Config::from_toml(
            "[pipeline]\nrule = \"strict\"\n[[inputs]]\nbind = \"127.0.0.1:1\"\n[[outputs]]\ntype = \"osc\"\n",
        )
        .unwrap_err();
        assert_eq!(
            e.0,
            [
                "pipeline.rule: expected one of paper, koma, found \"strict\"",
                "inputs[0].type: missing (one of vmc, koma)",
                "outputs[0].type: expected one of vmc, events, bvh, jsonl, found \"osc\"",
            ]
        );
    }

    #[test]
    fn default_is_valid() {
        let c = Config::default_config();
        assert_eq!(c.inputs.len(), 2);
        assert_eq!(c.outputs.len(), 1);
        assert_eq!(c.pipeline.delay_ms, 250.0);
        assert_eq!(c.inputs[0].receive_buffer, settings::inputs::RECEIVE_BUFFER);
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
