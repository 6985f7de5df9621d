//! The live control messages, sans-io: `/koma/set/{exposure,ease,window,lookahead,rule}`
//! parsed into a [`ControlCmd`], and `/koma/status` (answered by the daemon's control task).

use crate::core::settings;
use crate::core::signal::Span;
use crate::protocol::osc::{self, Message};

/// Live control, broadcast to every input.
#[derive(Debug, Clone)]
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

/// Parses one control message into a command (or a status request).
pub fn parse_control(m: &Message) -> Result<Option<ControlCmd>, String> {
    let mut args = Vec::new();
    if !m.args_into(&mut args) {
        return Err("malformed arguments".into());
    }
    use osc::Arg;
    fn stream_and<'x>(args: &[osc::Arg<'x>]) -> (Option<String>, Vec<osc::Arg<'x>>) {
        match args.first() {
            Some(Arg::Str(s)) if args.len() >= 2 => (Some(s.to_string()), args[1..].to_vec()),
            _ => (None, args.to_vec()),
        }
    }
    let span = |a: &Arg| -> Result<Span, String> {
        match a {
            Arg::Int(i) if *i > 0 => Ok(Span::Frames(*i as usize)),
            Arg::Str(s) => s.parse::<Span>(),
            _ => Err("expected frames (int) or a duration (\"200ms\")".into()),
        }
    };
    match m.addr {
        "/koma/status" => Ok(None),
        "/koma/set/exposure" => {
            let (stream, rest) = stream_and(&args);
            let on = match rest.first() {
                Some(Arg::Int(i)) => settings::exposure(*i as f64),
                Some(Arg::Float(f)) => settings::exposure(*f as f64),
                _ => return Err("exposure: expected an int from 1 to 8".into()),
            }
            .map_err(|e| format!("exposure: {e}"))?;
            let part = match rest.get(1) {
                Some(Arg::Str(p)) => Some(p.to_string()),
                None => None,
                _ => return Err("exposure: the part must be a string".into()),
            };
            Ok(Some(ControlCmd::Exposure { stream, part, on }))
        }
        "/koma/set/ease" => {
            let (stream, rest) = stream_and(&args);
            let weight = match rest.first() {
                Some(Arg::Float(f)) => settings::ease(*f as f64),
                Some(Arg::Double(f)) => settings::ease(*f),
                _ => return Err("ease: expected a float from 0 to 1".into()),
            }
            .map_err(|e| format!("ease: {e}"))?;
            Ok(Some(ControlCmd::Ease { stream, weight }))
        }
        "/koma/set/window" | "/koma/set/lookahead" => {
            let (stream, rest) = stream_and(&args);
            let s = span(rest.first().ok_or("expected a value")?)?;
            if matches!(s, Span::Millis(ms) if ms <= 0.0) {
                return Err("must be positive".into());
            }
            Ok(Some(if m.addr.ends_with("window") {
                ControlCmd::Window { stream, span: s }
            } else {
                ControlCmd::Lookahead { stream, span: s }
            }))
        }
        "/koma/set/rule" => {
            let (stream, rest) = stream_and(&args);
            let rule = match rest.first() {
                Some(Arg::Str("koma")) => crate::core::detect::Rule::Koma,
                Some(Arg::Str("paper")) => crate::core::detect::Rule::Paper,
                _ => return Err("rule: expected \"koma\" or \"paper\"".into()),
            };
            Ok(Some(ControlCmd::Rule { stream, rule }))
        }
        _ => Err("unknown control address".into()),
    }
}
