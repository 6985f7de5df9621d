//! Reading a TOML table as the configuration wants it: typed values with defaults, every
//! problem collected as `key: message` instead of stopping at the first ([`Ctx`]); a choice
//! read by the names its enum gives it ([`word`]).

use std::net::{IpAddr, SocketAddr};

use clap::ValueEnum;
use toml::Value;

use crate::core::settings::SettingError;
use crate::core::signal::Span;

/// 1-based line and column (in characters) of a byte offset.
pub(crate) fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let before = text.get(..offset).unwrap_or(text);
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().unwrap_or("").chars().count() + 1;
    (line, col)
}

pub(crate) struct Ctx {
    pub(crate) errors: Vec<String>,
}

pub(crate) type Table = toml::map::Map<String, Value>;

impl Ctx {
    pub(crate) fn err(&mut self, key: &str, msg: impl std::fmt::Display) {
        self.errors.push(format!("{key}: {msg}"));
    }

    pub(crate) fn known(&mut self, t: &Table, path: &str, keys: &[&str]) {
        for k in t.keys() {
            if !keys.contains(&k.as_str()) {
                // The nearest known key, if it is near (a typo or a neighbouring spelling).
                let near = keys
                    .iter()
                    .map(|&c| (strsim::jaro_winkler(k, c), c))
                    .filter(|(sim, _)| *sim >= 0.8)
                    .max_by(|a, b| a.0.total_cmp(&b.0))
                    .map_or(String::new(), |(_, c)| format!("did you mean `{c}`? "));
                self.err(
                    &join(path, k),
                    format!("unknown key ({near}expected one of: {})", keys.join(", ")),
                );
            }
        }
    }

    pub(crate) fn table<'a>(&mut self, t: &'a Table, path: &str, key: &str) -> Option<&'a Table> {
        match t.get(key) {
            None => None,
            Some(Value::Table(x)) => Some(x),
            Some(v) => {
                self.err(
                    &join(path, key),
                    format!("expected a table, found {}", v.type_str()),
                );
                None
            }
        }
    }

    pub(crate) fn str<'a>(
        &mut self,
        t: &'a Table,
        path: &str,
        key: &str,
        default: &'a str,
    ) -> &'a str {
        match t.get(key) {
            None => default,
            Some(Value::String(s)) => s,
            Some(v) => {
                self.err(
                    &join(path, key),
                    format!("expected a string, found {}", v.type_str()),
                );
                default
            }
        }
    }

    pub(crate) fn bool(&mut self, t: &Table, path: &str, key: &str, default: bool) -> bool {
        match t.get(key) {
            None => default,
            Some(Value::Boolean(b)) => *b,
            Some(v) => {
                self.err(
                    &join(path, key),
                    format!("expected true or false, found {}", v.type_str()),
                );
                default
            }
        }
    }

    pub(crate) fn num(
        &mut self,
        t: &Table,
        path: &str,
        key: &str,
        default: f64,
        lo: f64,
        hi: f64,
    ) -> f64 {
        let v = match t.get(key) {
            None => return default,
            Some(Value::Integer(i)) => *i as f64,
            Some(Value::Float(f)) => *f,
            Some(v) => {
                self.err(
                    &join(path, key),
                    format!("expected a number, found {}", v.type_str()),
                );
                return default;
            }
        };
        if !(lo..=hi).contains(&v) {
            self.err(
                &join(path, key),
                format!("expected {lo} to {hi}, found {v}"),
            );
            return default;
        }
        v
    }

    /// A number checked by one of [`settings`]' validators.
    pub(crate) fn checked<T>(
        &mut self,
        t: &Table,
        path: &str,
        key: &str,
        default: T,
        check: impl Fn(f64) -> Result<T, SettingError>,
    ) -> T {
        if !t.contains_key(key) {
            return default;
        }
        let v = self.num(t, path, key, f64::NAN, f64::NEG_INFINITY, f64::INFINITY);
        if v.is_nan() {
            return default;
        }
        check(v).unwrap_or_else(|e| {
            self.err(&join(path, key), e.to_string());
            default
        })
    }

    pub(crate) fn span(&mut self, t: &Table, path: &str, key: &str, default: Span) -> Span {
        match t.get(key) {
            None => default,
            Some(Value::Integer(i)) if *i >= 0 => Span::Frames(*i as usize),
            Some(Value::String(s)) => s.parse().unwrap_or_else(|e: String| {
                self.err(&join(path, key), e);
                default
            }),
            Some(v) => {
                self.err(
                    &join(path, key),
                    format!("expected a duration (\"200ms\") or frames, found {v}"),
                );
                default
            }
        }
    }

    pub(crate) fn addr(
        &mut self,
        t: &Table,
        path: &str,
        key: &str,
        default: SocketAddr,
    ) -> SocketAddr {
        let s = match t.get(key) {
            None => return default,
            Some(Value::String(s)) => s,
            Some(v) => {
                self.err(
                    &join(path, key),
                    format!("expected a string, found {}", v.type_str()),
                );
                return default;
            }
        };
        resolve(s).unwrap_or_else(|| {
            self.err(
                &join(path, key),
                format!("not a socket address: {s:?} (IP:port, or host:port that resolves)"),
            );
            default
        })
    }

    /// One of `T`'s values, by the name its enum gives it ([`word`]).
    pub(crate) fn choice<T: ValueEnum>(
        &mut self,
        t: &Table,
        path: &str,
        key: &str,
        default: T,
    ) -> T {
        self.one_of(t, path, key).unwrap_or(default)
    }

    /// A [`choice`](Ctx::choice) that must be made: missing is an error too. `None` where
    /// there is an error.
    pub(crate) fn required<T: ValueEnum>(&mut self, t: &Table, path: &str, key: &str) -> Option<T> {
        if !t.contains_key(key) {
            self.err(
                &join(path, key),
                format!("missing (one of {})", words::<T>()),
            );
            return None;
        }
        self.one_of(t, path, key)
    }

    /// `key` as one of `T`'s values; `None` where it is missing or names none (an error).
    fn one_of<T: ValueEnum>(&mut self, t: &Table, path: &str, key: &str) -> Option<T> {
        let v = t.get(key)?;
        let Value::String(s) = v else {
            self.err(
                &join(path, key),
                format!("expected a string, found {}", v.type_str()),
            );
            return None;
        };
        let found = T::value_variants()
            .iter()
            .find(|x| x.to_possible_value().is_some_and(|p| p.matches(s, false)))
            .cloned();
        if found.is_none() {
            self.err(
                &join(path, key),
                format!("expected one of {}, found {s:?}", words::<T>()),
            );
        }
        found
    }

    pub(crate) fn array<'a>(
        &mut self,
        t: &'a Table,
        path: &str,
        key: &str,
    ) -> Option<&'a Vec<Value>> {
        match t.get(key) {
            None => None,
            Some(Value::Array(a)) => Some(a),
            Some(v) => {
                self.err(
                    &join(path, key),
                    format!("expected an array, found {}", v.type_str()),
                );
                None
            }
        }
    }

    /// An array of IP addresses (an `allow` list); each entry that is not one is an error
    /// naming it (`inputs[0].allow[2]`). Missing: empty.
    pub(crate) fn ips(&mut self, t: &Table, path: &str, key: &str) -> Vec<IpAddr> {
        let mut ips = Vec::new();
        if let Some(a) = self.array(t, path, key) {
            for (k, x) in a.iter().enumerate() {
                match x.as_str().and_then(|s| s.parse::<IpAddr>().ok()) {
                    Some(ip) => ips.push(ip),
                    None => self.err(
                        &format!("{}[{k}]", join(path, key)),
                        format!("not an IP address: {x}"),
                    ),
                }
            }
        }
        ips
    }
}

/// A value as the configuration spells it: the name its enum gives it ([`ValueEnum`]:
/// `every-frame`, `koma`, `causal`) — the same in the TOML, in its errors and in the log.
pub use crate::core::settings::word;

/// Every name of `T`: `a, b, c`.
fn words<T: ValueEnum>() -> String {
    let all: Vec<String> = T::value_variants().iter().map(word).collect();
    all.join(", ")
}

pub(crate) fn join(path: &str, key: &str) -> String {
    if path.is_empty() {
        key.to_string()
    } else {
        format!("{path}.{key}")
    }
}

/// `IP:port`, or `host:port` (`localhost:39541`, as `koma replay --to` takes): the host's
/// first IPv4 address (`localhost` is 127.0.0.1 without asking a resolver), else its first.
pub(crate) fn resolve(s: &str) -> Option<SocketAddr> {
    if let Ok(a) = s.parse() {
        return Some(a);
    }
    let (host, port) = s.rsplit_once(':')?;
    let port: u16 = port.parse().ok()?;
    if host.eq_ignore_ascii_case("localhost") {
        return Some(SocketAddr::from(([127, 0, 0, 1], port)));
    }
    use std::net::ToSocketAddrs;
    let all: Vec<SocketAddr> = (host, port).to_socket_addrs().ok()?.collect();
    all.iter().find(|a| a.is_ipv4()).or(all.first()).copied()
}
