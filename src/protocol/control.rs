//! The live control messages, sans-io: `/koma/set/{exposure,ease,window,lookahead,rule}`
//! parsed into a [`ControlCmd`], `/koma/status` recognised (and encoded, for `koma status`),
//! and its reply (`/koma/status/reply`, the counters as name/value pairs) encoded and read.

use thiserror::Error;

use crate::core::settings::{self, SettingError};
use crate::core::signal::Span;
use crate::protocol::osc::{self, walk, Message, Visitor};

/// Asks for the counters.
pub const STATUS: &str = "/koma/status";
/// The answer to [`STATUS`].
pub const STATUS_REPLY: &str = "/koma/status/reply";

/// Live control, broadcast to every input.
#[derive(Debug, Clone, PartialEq)]
pub enum ControlCmd {
    Exposure {
        stream: Option<String>,
        part: Option<String>,
        on: u32,
    },
    Ease {
        stream: Option<String>,
        weight: f64,
    },
    Window {
        stream: Option<String>,
        span: Span,
    },
    Lookahead {
        stream: Option<String>,
        span: Span,
    },
    Rule {
        stream: Option<String>,
        rule: crate::core::detect::Rule,
    },
}

impl ControlCmd {
    /// The stream named (`None`: every stream, as `*` is).
    pub fn stream(&self) -> Option<&str> {
        match self {
            ControlCmd::Window { stream, .. }
            | ControlCmd::Lookahead { stream, .. }
            | ControlCmd::Rule { stream, .. }
            | ControlCmd::Exposure { stream, .. }
            | ControlCmd::Ease { stream, .. } => stream.as_deref().filter(|s| *s != "*"),
        }
    }

    /// Whether the command is meant for stream `id`.
    pub fn applies_to(&self, id: &str) -> bool {
        self.stream().is_none_or(|s| s == id)
    }
}

/// Parses one control message into a command (or a status request).
pub fn parse_control(m: &Message) -> Result<Option<ControlCmd>, ControlError> {
    let mut args = Vec::new();
    if !m.args_into(&mut args) {
        return Err(ControlError::MalformedArguments);
    }
    use osc::Arg;
    fn stream_and<'x>(args: &[osc::Arg<'x>]) -> (Option<String>, Vec<osc::Arg<'x>>) {
        match args.first() {
            Some(Arg::Str(s)) if args.len() >= 2 => (Some(s.to_string()), args[1..].to_vec()),
            _ => (None, args.to_vec()),
        }
    }
    let span = |a: &Arg| -> Result<Span, ControlError> {
        match a {
            Arg::Int(i) if *i > 0 => Ok(Span::Frames(*i as usize)),
            Arg::Str(s) => s.parse::<Span>().map_err(ControlError::Span),
            _ => Err(ControlError::Expected(
                "expected frames (int) or a duration (\"200ms\")",
            )),
        }
    };
    match m.addr {
        STATUS => Ok(None),
        "/koma/set/exposure" => {
            let (stream, rest) = stream_and(&args);
            let on = match rest.first() {
                Some(Arg::Int(i)) => settings::exposure(*i as f64),
                Some(Arg::Float(f)) => settings::exposure(*f as f64),
                _ => {
                    return Err(ControlError::Expected(
                        "exposure: expected an int from 1 to 8",
                    ))
                }
            }
            .map_err(|e| ControlError::OutOfRange("exposure", e))?;
            let part = match rest.get(1) {
                Some(Arg::Str(p)) => Some(p.to_string()),
                None => None,
                _ => {
                    return Err(ControlError::Expected(
                        "exposure: the part must be a string",
                    ))
                }
            };
            Ok(Some(ControlCmd::Exposure { stream, part, on }))
        }
        "/koma/set/ease" => {
            let (stream, rest) = stream_and(&args);
            let weight = match rest.first() {
                Some(Arg::Float(f)) => settings::ease(*f as f64),
                Some(Arg::Double(f)) => settings::ease(*f),
                // `0` and `1` are weights too, however a tool types them.
                Some(Arg::Int(i)) => settings::ease(*i as f64),
                _ => {
                    return Err(ControlError::Expected(
                        "ease: expected a number from 0 to 1",
                    ))
                }
            }
            .map_err(|e| ControlError::OutOfRange("ease", e))?;
            Ok(Some(ControlCmd::Ease { stream, weight }))
        }
        "/koma/set/window" | "/koma/set/lookahead" => {
            let (stream, rest) = stream_and(&args);
            let s = span(
                rest.first()
                    .ok_or(ControlError::Expected("expected a value"))?,
            )?;
            if matches!(s, Span::Millis(ms) if ms <= 0.0) || s == Span::Frames(0) {
                return Err(ControlError::Expected("must be positive"));
            }
            if matches!(s, Span::Millis(ms) if ms > settings::MAX_SPAN_MS)
                || matches!(s, Span::Frames(n) if n > settings::MAX_SPAN_FRAMES)
            {
                return Err(ControlError::Expected(
                    "at most 2 s (or 480 frames): a longer window or lookahead is not a beat",
                ));
            }
            Ok(Some(if m.addr.ends_with("window") {
                ControlCmd::Window { stream, span: s }
            } else {
                ControlCmd::Lookahead { stream, span: s }
            }))
        }
        "/koma/set/rule" => {
            let (stream, rest) = stream_and(&args);
            // By the enum's own names (the config's and the command line's).
            let rule = match rest.first() {
                Some(Arg::Str(s)) => {
                    <crate::core::detect::Rule as clap::ValueEnum>::from_str(s, false).ok()
                }
                _ => None,
            };
            let Some(rule) = rule else {
                return Err(ControlError::Expected(
                    "rule: expected \"koma\" or \"paper\"",
                ));
            };
            Ok(Some(ControlCmd::Rule { stream, rule }))
        }
        _ => Err(ControlError::UnknownAddress),
    }
}

/// The command as the OSC message that asks for it (`/koma/set/window cam1 "150ms"`), for
/// logs: the words a user sends, not Rust's.
impl std::fmt::Display for ControlCmd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (addr, stream) = match self {
            ControlCmd::Exposure { stream, .. } => ("exposure", stream),
            ControlCmd::Ease { stream, .. } => ("ease", stream),
            ControlCmd::Window { stream, .. } => ("window", stream),
            ControlCmd::Lookahead { stream, .. } => ("lookahead", stream),
            ControlCmd::Rule { stream, .. } => ("rule", stream),
        };
        write!(f, "/koma/set/{addr}")?;
        if let Some(s) = stream {
            write!(f, " {s:?}")?;
        }
        match self {
            ControlCmd::Exposure { part, on, .. } => {
                write!(f, " {on}")?;
                if let Some(p) = part {
                    write!(f, " {p:?}")?;
                }
                Ok(())
            }
            ControlCmd::Ease { weight, .. } => write!(f, " {weight}"),
            ControlCmd::Window { span, .. } | ControlCmd::Lookahead { span, .. } => match span {
                Span::Frames(n) => write!(f, " {n}"),
                Span::Millis(_) => write!(f, " \"{span}\""),
            },
            ControlCmd::Rule { rule, .. } => {
                write!(f, " \"{}\"", crate::core::settings::word(rule))
            }
        }
    }
}

/// Why a control message was rejected.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ControlError {
    #[error("malformed arguments")]
    MalformedArguments,
    /// The OSC framing of the datagram is broken.
    #[error("{0}")]
    MalformedDatagram(&'static str),
    #[error("{0}")]
    Expected(&'static str),
    #[error("{0}: {1}")]
    OutOfRange(&'static str, SettingError),
    #[error("{0}")]
    Span(String),
    #[error("unknown control address")]
    UnknownAddress,
}

/// One request of a control datagram.
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    /// A live change for the input tasks.
    Set(ControlCmd),
    /// `/koma/status`: send the counters back.
    Status,
}

/// A control message koma did not take: its address (`?` when the framing is broken) and
/// why.
#[derive(Debug, Clone, PartialEq)]
pub struct Rejected {
    pub address: String,
    pub error: ControlError,
}

/// Every request of a control datagram, in order.
pub fn parse_datagram(bytes: &[u8]) -> Vec<Result<Request, Rejected>> {
    struct Requests(Vec<Result<Request, Rejected>>);
    impl<'a> Visitor<'a> for Requests {
        fn message(&mut self, m: Message<'a>) {
            self.0.push(match parse_control(&m) {
                Ok(Some(cmd)) => Ok(Request::Set(cmd)),
                Ok(None) => Ok(Request::Status),
                Err(error) => Err(Rejected {
                    address: m.addr.to_string(),
                    error,
                }),
            });
        }
        fn malformed(&mut self, why: &'static str) {
            self.0.push(Err(Rejected {
                address: "?".into(),
                error: ControlError::MalformedDatagram(why),
            }));
        }
    }
    let mut r = Requests(Vec::new());
    walk(bytes, &mut r);
    r.0
}

/// The reply to [`STATUS`]: each counter as a string and an int64, into `buf`.
pub fn encode_status_reply(counters: &[(&'static str, u64)], buf: &mut Vec<u8>) {
    let mut args = Vec::new();
    for (k, v) in counters {
        args.push(rosc::OscType::String((*k).into()));
        args.push(rosc::OscType::Long(*v as i64));
    }
    osc::encode_rosc(
        &rosc::OscPacket::Message(rosc::OscMessage {
            addr: STATUS_REPLY.into(),
            args,
        }),
        buf,
    );
}

/// A [`STATUS`] request, into `buf`.
pub fn encode_status_request(buf: &mut Vec<u8>) {
    osc::encode_rosc(
        &rosc::OscPacket::Message(rosc::OscMessage {
            addr: STATUS.into(),
            args: vec![],
        }),
        buf,
    );
}

/// The counters of a [`STATUS_REPLY`] datagram, in its order; `None` when it is not one.
pub fn parse_status_reply(bytes: &[u8]) -> Option<Vec<(String, i64)>> {
    let m = osc::parse_message(bytes).filter(|m| m.addr == STATUS_REPLY)?;
    let mut args = Vec::new();
    if !m.args_into(&mut args) {
        return None;
    }
    Some(
        args.chunks(2)
            .filter_map(|kv| match kv {
                [osc::Arg::Str(k), osc::Arg::Long(v)] => Some((k.to_string(), *v)),
                _ => None,
            })
            .collect(),
    )
}

#[cfg(test)]
mod status_tests {
    /// A reply reads back as the counters it was encoded from; other datagrams are not one.
    #[test]
    fn a_status_reply_reads_back() {
        let mut buf = Vec::new();
        super::encode_status_reply(&[("datagrams", 3), ("bytes", 1 << 40)], &mut buf);
        let got = super::parse_status_reply(&buf).unwrap();
        assert_eq!(
            got,
            [("datagrams".to_string(), 3), ("bytes".to_string(), 1 << 40)]
        );
        let mut req = Vec::new();
        super::encode_status_request(&mut req);
        assert_eq!(super::parse_status_reply(&req), None);
    }
}

#[cfg(test)]
mod display_tests {
    use super::*;

    /// A logged command reads as the message that asked for it.
    #[test]
    fn commands_display_as_the_messages_that_ask_for_them() {
        let cases = [
            (
                ControlCmd::Window {
                    stream: Some("cam1".into()),
                    span: Span::Millis(150.0),
                },
                r#"/koma/set/window "cam1" "150ms""#,
            ),
            (
                ControlCmd::Lookahead {
                    stream: None,
                    span: Span::Frames(12),
                },
                "/koma/set/lookahead 12",
            ),
            (
                ControlCmd::Exposure {
                    stream: Some("*".into()),
                    part: Some("arms".into()),
                    on: 2,
                },
                r#"/koma/set/exposure "*" 2 "arms""#,
            ),
            (
                ControlCmd::Ease {
                    stream: None,
                    weight: 0.25,
                },
                "/koma/set/ease 0.25",
            ),
            (
                ControlCmd::Rule {
                    stream: None,
                    rule: crate::core::detect::Rule::Paper,
                },
                r#"/koma/set/rule "paper""#,
            ),
        ];
        for (cmd, text) in cases {
            assert_eq!(cmd.to_string(), text);
            assert!(!text.contains("Some(") && !text.contains("Millis"));
        }
    }
}
