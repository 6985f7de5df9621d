//! OSC 1.0 on the wire: a borrowed, allocation-free reader for the hot path and a small
//! writer into a caller-owned buffer (the tokio-util codec for `UdpFramed` is the daemon's,
//! in `daemon::codec`).
//!
//! Owns: bytes ↔ OSC messages. It knows nothing of VMC or koma addresses.
//!
//! Invariants: [`walk`] never panics and never allocates; a malformed element is reported
//! once through the visitor and the walk goes on with the next element of the enclosing
//! bundle (so one bad message never drops the rest of a frame). rosc is
//! used for everything off the hot path (events, control, status) and as the reference the
//! tests hold the fast paths to.

/// Largest datagram koma reads (a 55-bone VMC bundle is ~4.6 KB; rosc's MTU of 1536 is
/// too small and silently truncates).
pub const MAX_DATAGRAM: usize = 65536;

/// One OSC argument, borrowed from the datagram.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Arg<'a> {
    Int(i32),
    Float(f32),
    Str(&'a str),
    Blob(&'a [u8]),
    Long(i64),
    Double(f64),
    Time(u64),
    Bool(bool),
    Nil,
    Other(char),
}

/// One message: address, type tags (without the comma) and the raw argument bytes.
#[derive(Debug, Clone, Copy)]
pub struct Message<'a> {
    pub addr: &'a str,
    pub tags: &'a str,
    args: &'a [u8],
    /// The whole message as received (for passing it through unchanged).
    pub raw: &'a [u8],
    /// Which of the walk's [`KnownHead`]s this message starts with (its index), if any: the
    /// address and tags are then those, and a protocol can branch on the index.
    pub known: Option<usize>,
}

impl<'a> Message<'a> {
    /// The arguments, decoded lazily. Yields `None` once where the bytes run out or a tag is
    /// unknown, then stops.
    pub fn args(&self) -> ArgIter<'a> {
        ArgIter {
            tags: self.tags.as_bytes(),
            data: self.args,
            failed: false,
        }
    }

    /// When the type tags start `s` and `N` × `f` (VMC's bone transforms): that string and
    /// those floats, read in one pass without the per-argument iterator.
    pub fn str_and_floats<const N: usize>(&self) -> Option<(&'a str, [f32; N])> {
        let t = self.tags.as_bytes();
        if t.first() != Some(&b's') || t.len() < N + 1 || t[1..=N].iter().any(|&c| c != b'f') {
            return None;
        }
        str_and_floats(self.args)
    }

    /// When the arguments start with exactly `head` (a string as it is on the wire: its
    /// bytes, a NUL and the padding, as [`Writer::str`] writes it) followed by `N` floats: those
    /// floats. The caller has checked the type tags. This is [`Message::str_and_floats`]
    /// with the string compared, not scanned, for a string expected in advance (a VMC
    /// sender's next bone); `None` when it is not that string (the caller reads it then).
    pub fn floats_after<const N: usize>(&self, head: &[u8]) -> Option<[f32; N]> {
        be_floats(strip_wire(self.args, head)?)
    }

    /// Decodes all arguments into `out` (cleared); false if any is malformed.
    pub fn args_into(&self, out: &mut Vec<Arg<'a>>) -> bool {
        out.clear();
        for a in self.args() {
            match a {
                Some(a) => out.push(a),
                None => return false,
            }
        }
        true
    }
}

pub struct ArgIter<'a> {
    tags: &'a [u8],
    data: &'a [u8],
    failed: bool,
}

impl<'a> Iterator for ArgIter<'a> {
    type Item = Option<Arg<'a>>;
    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        let (&t, rest) = self.tags.split_first()?;
        self.tags = rest;
        let r = read_arg(t, &mut self.data);
        if r.is_none() {
            self.failed = true;
        }
        Some(r)
    }
}

fn take<'a>(d: &mut &'a [u8], n: usize) -> Option<&'a [u8]> {
    if d.len() < n {
        return None;
    }
    let (a, b) = d.split_at(n);
    *d = b;
    Some(a)
}

fn read_u32(d: &mut &[u8]) -> Option<u32> {
    take(d, 4).map(|b| u32::from_be_bytes([b[0], b[1], b[2], b[3]]))
}

fn read_u64(d: &mut &[u8]) -> Option<u64> {
    take(d, 8).map(|b| u64::from_be_bytes(b.try_into().unwrap_or([0; 8])))
}

/// Arguments of type tags `s` then `N` × `f` (VMC's bone transforms), read in one pass
/// (the caller has checked the tags).
fn str_and_floats<const N: usize>(mut args: &[u8]) -> Option<(&str, [f32; N])> {
    let s = read_str(&mut args)?;
    Some((s, be_floats(args)?))
}

/// The first `N` OSC floats (big-endian) of `raw`; `None` when it is shorter than that.
#[inline]
pub fn be_floats<const N: usize>(raw: &[u8]) -> Option<[f32; N]> {
    let raw = raw.get(..4 * N)?;
    let mut f = [0f32; N];
    for (x, b) in f.iter_mut().zip(raw.chunks_exact(4)) {
        *x = f32::from_be_bytes([b[0], b[1], b[2], b[3]]);
    }
    Some(f)
}

/// `data.strip_prefix(head)`, compared eight bytes at a time in line: the heads compared are
/// short (a VMC frame's ~110 compares — each bone message's address and tags, then its bone's
/// name — are 8–32 bytes), and a call to `memcmp`
/// for each cost more than the compare (callgrind, the input path at 100 senders: 108 calls
/// a datagram, 1.5 % of its instructions).
#[inline(always)]
pub(crate) fn strip_wire<'a>(data: &'a [u8], head: &[u8]) -> Option<&'a [u8]> {
    let n = head.len();
    if data.len() < n {
        return None;
    }
    let (a, rest) = data.split_at(n);
    let word = |s: &[u8], i: usize| u64::from_le_bytes(s[i..i + 8].try_into().expect("8 bytes"));
    let same = if !(8..=64).contains(&n) {
        a == head
    } else {
        // Whole words, then the last eight bytes (overlapping the last word compared).
        let mut i = 0;
        while i + 8 < n && word(a, i) == word(head, i) {
            i += 8;
        }
        i + 8 >= n && word(a, n - 8) == word(head, n - 8)
    };
    same.then_some(rest)
}

/// A message's address and type tags known in advance (a protocol's per-frame messages),
/// as they are on the wire: a message that starts with these bytes is split by one compare
/// instead of two string scans, with the same result.
#[derive(Debug, Clone)]
pub struct KnownHead {
    wire: Vec<u8>,
    addr: &'static str,
    tags: &'static str,
}

impl KnownHead {
    /// `tags` without the leading comma.
    pub fn new(addr: &'static str, tags: &'static str) -> KnownHead {
        let mut wire = Vec::new();
        let mut w = Writer::new(&mut wire);
        w.str(addr);
        w.str(&format!(",{tags}"));
        KnownHead { wire, addr, tags }
    }
}

/// A NUL-terminated, 4-byte padded OSC string.
fn read_str<'a>(d: &mut &'a [u8]) -> Option<&'a str> {
    let end = d.iter().position(|&b| b == 0)?;
    let b = &d[..end];
    // OSC addresses, type tags and VMC bone names are ASCII: checking that is a word-at-a-time
    // scan, where full UTF-8 validation of short strings goes byte by byte (it was a quarter
    // of VMC decoding under callgrind).
    let s = if b.is_ascii() {
        // SAFETY: every ASCII byte string is valid UTF-8.
        unsafe { std::str::from_utf8_unchecked(b) }
    } else {
        std::str::from_utf8(b).ok()?
    };
    let padded = (end + 4) & !3;
    take(d, padded.min(d.len()).max(end + 1))?;
    Some(s)
}

fn read_arg<'a>(t: u8, d: &mut &'a [u8]) -> Option<Arg<'a>> {
    Some(match t {
        b'i' => Arg::Int(read_u32(d)? as i32),
        b'f' => Arg::Float(f32::from_bits(read_u32(d)?)),
        b's' | b'S' => Arg::Str(read_str(d)?),
        b'b' => {
            let n = read_u32(d)? as usize;
            let blob = take(d, n)?;
            let pad = (4 - n % 4) % 4;
            take(d, pad.min(d.len()))?;
            Arg::Blob(blob)
        }
        b'h' => Arg::Long(read_u64(d)? as i64),
        b'd' => Arg::Double(f64::from_bits(read_u64(d)?)),
        b't' => Arg::Time(read_u64(d)?),
        b'c' | b'r' | b'm' => {
            read_u32(d)?;
            Arg::Other(t as char)
        }
        b'T' => Arg::Bool(true),
        b'F' => Arg::Bool(false),
        b'N' | b'I' | b'[' | b']' => Arg::Nil,
        _ => return None,
    })
}

/// What the walk reports.
pub trait Visitor<'a> {
    fn message(&mut self, msg: Message<'a>);
    /// A bundle element's bytes (a message or a bundle, not yet parsed), offered first: a
    /// visitor that takes it whole (a protocol's per-frame message in its one common form,
    /// read in one pass without building a [`Message`]) returns `true`, and the walk goes
    /// on with the next element; `false` (the default) and the walk parses it as usual.
    /// Taking an element must mean exactly what [`Visitor::message`] would have done with it.
    #[inline]
    fn element(&mut self, _elem: &'a [u8]) -> bool {
        false
    }
    /// A bundle closed; `depth` 0 is a top-level bundle (a frame boundary for VMC).
    fn bundle_end(&mut self, _depth: usize) {}
    /// An element could not be parsed; `why` is static text.
    fn malformed(&mut self, why: &'static str);
}

/// Bundles nested deeper than this are reported malformed (bounds the recursion).
pub const MAX_DEPTH: usize = 8;

/// Walks one datagram: a message or a (nested) bundle.
pub fn walk<'a>(data: &'a [u8], v: &mut impl Visitor<'a>) {
    walk_at(data, v, 0, &[])
}

/// [`walk`], splitting messages that start with one of `known` by one compare each (see
/// [`KnownHead`]).
pub fn walk_known<'a>(data: &'a [u8], v: &mut impl Visitor<'a>, known: &[KnownHead]) {
    walk_at(data, v, 0, known)
}

/// What [`walk_limited`] reports, in datagram order.
#[derive(Debug, Clone, Copy)]
pub enum Element<'a> {
    /// A message within the limit.
    Message(Message<'a>),
    /// A bundle closed at this depth (0 = top level).
    BundleEnd(usize),
    /// A message beyond the limit: dropped unread.
    OverLimit,
    /// The framing is broken here (the rest of that element is skipped).
    Malformed(&'static str),
}

/// [`walk`] through one callback, reading at most `max_messages` messages of the datagram
/// (the protocols' entry points are built on it).
pub fn walk_limited<'a>(data: &'a [u8], max_messages: usize, on: &mut dyn FnMut(Element<'a>)) {
    struct Limited<'x, 'a> {
        on: &'x mut dyn FnMut(Element<'a>),
        messages: usize,
        max_messages: usize,
    }
    impl<'a> Visitor<'a> for Limited<'_, 'a> {
        fn message(&mut self, m: Message<'a>) {
            self.messages += 1;
            (self.on)(if self.messages > self.max_messages {
                Element::OverLimit
            } else {
                Element::Message(m)
            });
        }
        fn bundle_end(&mut self, depth: usize) {
            (self.on)(Element::BundleEnd(depth));
        }
        fn malformed(&mut self, why: &'static str) {
            (self.on)(Element::Malformed(why));
        }
    }
    walk(
        data,
        &mut Limited {
            on,
            messages: 0,
            max_messages,
        },
    );
}

fn walk_at<'a>(data: &'a [u8], v: &mut impl Visitor<'a>, depth: usize, known: &[KnownHead]) {
    if data.starts_with(b"#bundle\0") {
        if depth >= MAX_DEPTH {
            v.malformed("bundles nested too deep");
            return;
        }
        let mut d = &data[8..];
        if take(&mut d, 8).is_none() {
            v.malformed("bundle without a time tag");
            return;
        }
        while !d.is_empty() {
            let Some(n) = read_u32(&mut d) else {
                v.malformed("truncated bundle element size");
                break;
            };
            let n = n as usize;
            if n > d.len() || !n.is_multiple_of(4) {
                v.malformed("bundle element overruns the datagram");
                break;
            }
            let (elem, rest) = d.split_at(n);
            if !v.element(elem) {
                walk_at(elem, v, depth + 1, known);
            }
            d = rest;
        }
        v.bundle_end(depth);
    } else if let Some(m) = known.iter().enumerate().find_map(|(i, k)| {
        strip_wire(data, &k.wire).map(|args| Message {
            addr: k.addr,
            tags: k.tags,
            args,
            raw: data,
            known: Some(i),
        })
    }) {
        v.message(m)
    } else {
        match parse_message(data) {
            Some(m) => v.message(m),
            None => v.malformed("not an OSC message"),
        }
    }
}

/// Parses one message (no bundle).
pub fn parse_message(data: &[u8]) -> Option<Message<'_>> {
    if data.first() != Some(&b'/') {
        return None;
    }
    let mut d = data;
    let addr = read_str(&mut d)?;
    if d.is_empty() {
        // OSC 1.0 allows a message without a type tag string (old senders).
        return Some(Message {
            addr,
            tags: "",
            args: d,
            raw: data,
            known: None,
        });
    }
    let tags = read_str(&mut d)?;
    let tags = tags.strip_prefix(',')?;
    Some(Message {
        addr,
        tags,
        args: d,
        raw: data,
        known: None,
    })
}

/// Writes OSC into a caller-owned buffer without allocating per message.
pub struct Writer<'b> {
    pub buf: &'b mut Vec<u8>,
}

impl<'b> Writer<'b> {
    pub fn new(buf: &'b mut Vec<u8>) -> Self {
        Writer { buf }
    }
    pub fn str(&mut self, s: &str) {
        self.buf.extend_from_slice(s.as_bytes());
        let pad = 4 - s.len() % 4;
        self.buf.extend(std::iter::repeat_n(0u8, pad));
    }
    pub fn i32(&mut self, v: i32) {
        self.buf.extend_from_slice(&v.to_be_bytes());
    }
    pub fn f32(&mut self, v: f32) {
        self.buf.extend_from_slice(&v.to_bits().to_be_bytes());
    }
    pub fn f64(&mut self, v: f64) {
        self.buf.extend_from_slice(&v.to_bits().to_be_bytes());
    }
    pub fn blob(&mut self, b: &[u8]) {
        self.i32(b.len() as i32);
        self.buf.extend_from_slice(b);
        self.buf
            .extend(std::iter::repeat_n(0u8, (4 - b.len() % 4) % 4));
    }
    /// Starts a bundle with the "immediately" time tag.
    pub fn bundle_start(&mut self) {
        self.buf.extend_from_slice(b"#bundle\0");
        self.buf.extend_from_slice(&1u64.to_be_bytes());
    }
    /// Starts a bundle element; returns the place of its size, for [`Self::element_end`].
    pub fn element_start(&mut self) -> usize {
        let at = self.buf.len();
        self.buf.extend_from_slice(&[0; 4]);
        at
    }
    pub fn element_end(&mut self, at: usize) {
        let n = (self.buf.len() - at - 4) as u32;
        self.buf[at..at + 4].copy_from_slice(&n.to_be_bytes());
    }
}

/// Encodes a rosc packet into `buf` (cleared first): the path for everything but VMC frames.
pub fn encode_rosc(p: &rosc::OscPacket, buf: &mut Vec<u8>) {
    buf.clear();
    // Writing into a Vec cannot fail.
    let _ = rosc::encoder::encode_into(p, buf);
}

#[cfg(test)]
mod tests {
    use super::*;
    use rosc::{OscBundle, OscMessage, OscPacket, OscTime, OscType};

    proptest::proptest! {
        /// The word-at-a-time prefix compare is `strip_prefix`: heads of every length from
        /// empty to past its word path, data equal to the head, shorter, longer, or differing
        /// in one byte anywhere.
        #[test]
        fn strip_wire_is_strip_prefix(
            head in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..80),
            tail in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..12),
            cut in 0usize..90,
            flip in proptest::option::of((0usize..92, 1u8..=255)),
        ) {
            let mut data = head.clone();
            data.extend_from_slice(&tail);
            data.truncate(cut.max(head.len().saturating_sub(3)));
            if let Some((at, x)) = flip {
                if let Some(b) = data.get_mut(at) {
                    *b ^= x;
                }
            }
            proptest::prop_assert_eq!(strip_wire(&data, &head), data.strip_prefix(&head[..]));
        }
    }

    struct Collect(Vec<(String, String, Vec<String>)>, usize, usize);
    impl<'a> Visitor<'a> for Collect {
        fn message(&mut self, m: Message<'a>) {
            let args = m.args().map(|a| format!("{a:?}")).collect();
            self.0.push((m.addr.to_string(), m.tags.to_string(), args));
        }
        fn bundle_end(&mut self, _: usize) {
            self.1 += 1;
        }
        fn malformed(&mut self, _: &'static str) {
            self.2 += 1;
        }
    }

    fn bone(name: &str, v: f32) -> OscPacket {
        OscPacket::Message(OscMessage {
            addr: "/VMC/Ext/Bone/Pos".into(),
            args: vec![
                OscType::String(name.into()),
                OscType::Float(v),
                OscType::Float(-v),
            ],
        })
    }

    #[test]
    fn walks_what_rosc_encodes_nested() {
        let inner = OscPacket::Bundle(OscBundle {
            timetag: OscTime::from((0, 1)),
            content: vec![bone("Head", 2.0)],
        });
        let p = OscPacket::Bundle(OscBundle {
            timetag: OscTime::from((0, 1)),
            content: vec![bone("Hips", 1.0), inner, bone("Chest", 3.5)],
        });
        let bytes = rosc::encoder::encode(&p).unwrap();
        let mut c = Collect(Vec::new(), 0, 0);
        walk(&bytes, &mut c);
        assert_eq!(c.0.len(), 3);
        assert_eq!(
            c.0[1].2,
            vec![
                "Some(Str(\"Head\"))",
                "Some(Float(2.0))",
                "Some(Float(-2.0))"
            ]
        );
        assert_eq!((c.1, c.2), (2, 0));
    }

    /// Messages split by a known head are the messages the general parser reads, byte for
    /// byte, and a near miss (another tag, a different address, odd padding, cut short)
    /// falls through to it.
    #[test]
    fn known_heads_split_messages_as_the_parser_does() {
        let known = [KnownHead::new("/VMC/Ext/Bone/Pos", "sfffffff")];
        let msg = |addr: &str, tags: &str, tail: &[u8]| {
            let mut b = Vec::new();
            let mut w = Writer::new(&mut b);
            w.str(addr);
            w.str(tags);
            b.extend_from_slice(tail);
            b
        };
        let mut floats = Vec::new();
        Writer::new(&mut floats).str("Hips");
        for i in 0..7 {
            floats.extend_from_slice(&(i as f32 * 0.5).to_be_bytes());
        }
        let mut odd_pad = msg("/VMC/Ext/Bone/Pos", ",sfffffff", &floats);
        odd_pad[18] = 7; // a padding byte that is not zero
        let cases = [
            msg("/VMC/Ext/Bone/Pos", ",sfffffff", &floats),
            msg("/VMC/Ext/Bone/Pos", ",sfffffffi", &floats),
            msg("/VMC/Ext/Bone/Pox", ",sfffffff", &floats),
            msg("/VMC/Ext/Bone/Pos", ",sfffffff", &floats[..12]),
            msg("/VMC/Ext/Bone/Pos", ",sfffffff", &[]),
            odd_pad,
        ];
        let mut bundle = Vec::new();
        let mut w = Writer::new(&mut bundle);
        w.bundle_start();
        for c in &cases {
            let at = w.element_start();
            w.buf.extend_from_slice(c);
            w.element_end(at);
        }
        struct Split(Vec<String>);
        impl<'a> Visitor<'a> for Split {
            fn message(&mut self, m: Message<'a>) {
                let f = m.str_and_floats::<7>();
                let (a, t) = (m.addr, m.tags);
                self.0
                    .push(format!("{a} {t} {:?} {:?} {f:?}", m.args, m.raw));
            }
            fn bundle_end(&mut self, depth: usize) {
                self.0.push(format!("end {depth}"));
            }
            fn malformed(&mut self, why: &'static str) {
                self.0.push(why.to_string());
            }
        }
        let split = |known: &[KnownHead]| {
            let mut v = Split(Vec::new());
            walk_known(&bundle, &mut v, known);
            v.0
        };
        let (fast, general) = (split(&known), split(&[]));
        assert_eq!(fast.len(), cases.len() + 1);
        assert_eq!(fast, general);
        // The first case is the known head itself; its floats come out of the compare too.
        let m = parse_message(&cases[0]).unwrap();
        let mut name = Vec::new();
        Writer::new(&mut name).str("Hips");
        assert_eq!(
            m.floats_after::<7>(&name),
            m.str_and_floats::<7>().map(|(_, f)| f)
        );
        assert_eq!(m.floats_after::<7>(b"Hip\0"), None);
    }

    #[test]
    fn writer_matches_rosc_bytes() {
        let p = OscPacket::Message(OscMessage {
            addr: "/koma/x".into(),
            args: vec![
                OscType::String("abcd".into()),
                OscType::Int(-7),
                OscType::Float(1.5),
                OscType::Double(2.25),
                OscType::Blob(vec![1, 2, 3]),
            ],
        });
        let want = rosc::encoder::encode(&p).unwrap();
        let mut buf = Vec::new();
        let mut w = Writer::new(&mut buf);
        w.str("/koma/x");
        w.str(",sifdb");
        w.str("abcd");
        w.i32(-7);
        w.f32(1.5);
        w.f64(2.25);
        w.blob(&[1, 2, 3]);
        assert_eq!(buf, want);
    }

    #[test]
    fn truncated_bundle_keeps_the_good_part() {
        let p = OscPacket::Bundle(OscBundle {
            timetag: OscTime::from((0, 1)),
            content: vec![bone("Hips", 1.0), bone("Spine", 2.0)],
        });
        let bytes = rosc::encoder::encode(&p).unwrap();
        let cut = &bytes[..bytes.len() - 6];
        let mut c = Collect(Vec::new(), 0, 0);
        walk(cut, &mut c);
        assert_eq!(c.0.len(), 1);
        assert_eq!(c.2, 1);
    }

    #[test]
    fn garbage_never_panics() {
        let mut c = Collect(Vec::new(), 0, 0);
        for n in 0..64usize {
            let junk: Vec<u8> = (0..n).map(|i| (i * 37 + n) as u8).collect();
            walk(&junk, &mut c);
            let mut b = b"#bundle\0\0\0\0\0\0\0\0\x01\xff\xff\xff\xff".to_vec();
            b.extend_from_slice(&junk);
            walk(&b, &mut c);
        }
    }
}
