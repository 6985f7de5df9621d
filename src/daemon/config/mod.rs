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
//!
//! Rooms: this file holds the sections' types and their defaults; `pipeline` the
//! `[pipeline]` section with the delay each rate runs at ([`RatePlan`]); `read` the TOML read
//! section by section ([`Config::from_toml`]); `reader` the typed, error-collecting reading
//! of one value; `checks` the checks across sections.

pub(crate) mod checks;
mod pipeline;
mod read;
mod reader;

pub use pipeline::{PipelineSection, RatePlan};
pub(crate) use reader::resolve;
pub use reader::word;

use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;

use serde::Serialize;

use crate::core::settings::{self, ports};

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
    /// The default configuration ([`Config::default`]), what `config/koma.toml` states.
    pub fn default_config() -> Config {
        Config::default()
    }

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

#[cfg(test)]
mod tests;
