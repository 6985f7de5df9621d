//! The tokio-util codec for `UdpFramed`: every datagram becomes one [`Datagram`], consumed
//! whole before anything parses it. `UdpFramed` re-feeds bytes a decoder leaves behind, so a
//! decoder that failed without consuming would see the same bad datagram forever; parsing
//! (sans-io, in [`protocol`](crate::protocol)) happens afterwards.

use bytes::{Bytes, BytesMut};
use tokio_util::codec::{Decoder, Encoder};

/// One received datagram, whole.
#[derive(Debug, Clone)]
pub struct Datagram(pub Bytes);

/// The `UdpFramed` codec: every datagram becomes one [`Datagram`], consumed whole; parsing
/// happens afterwards, so a bad datagram can never be handed back again.
#[derive(Debug, Default, Clone, Copy)]
pub struct DatagramCodec;

impl Decoder for DatagramCodec {
    type Item = Datagram;
    type Error = std::io::Error;
    fn decode(&mut self, src: &mut BytesMut) -> Result<Option<Datagram>, std::io::Error> {
        if src.is_empty() {
            // Nothing left of this datagram (or a 0-byte one): ask for the next.
            return Ok(None);
        }
        let all = src.split_to(src.len());
        Ok(Some(Datagram(all.freeze())))
    }
}

impl Encoder<Bytes> for DatagramCodec {
    type Error = std::io::Error;
    fn encode(&mut self, item: Bytes, dst: &mut BytesMut) -> Result<(), std::io::Error> {
        dst.extend_from_slice(&item);
        Ok(())
    }
}
