//! glTF's two containers ([`Container`]) and the file's bytes in each ([`encode`]): the
//! binary GLB, or JSON with the buffer in a base64 `data:` URI.

use std::path::Path;

use anyhow::{bail, Result};
use gltf_json as json;

/// glTF's two containers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Container {
    /// Binary glTF: JSON and buffer in one file.
    Glb,
    /// JSON, the buffer embedded as a base64 `data:` URI (one file, a third larger).
    Gltf,
}

impl Container {
    /// By the file's extension (`.glb`, `.gltf`, any case); `None` for any other.
    pub fn of_path(path: &Path) -> Option<Container> {
        let ext = path.extension()?.to_string_lossy().to_ascii_lowercase();
        match ext.as_str() {
            "glb" => Some(Container::Glb),
            "gltf" => Some(Container::Gltf),
            _ => None,
        }
    }
}

/// The file's bytes in `container`.
pub fn encode(root: &json::Root, bin: &[u8], container: Container) -> Result<Vec<u8>> {
    match container {
        Container::Glb => {
            let mut text = root.to_vec()?;
            while !text.len().is_multiple_of(4) {
                text.push(b' ');
            }
            let total = 12 + 8 + text.len() + if bin.is_empty() { 0 } else { 8 + bin.len() };
            let Ok(total32) = u32::try_from(total) else {
                bail!("{total} bytes: more than a GLB can hold (4 GiB); write a shorter take");
            };
            let mut out = Vec::with_capacity(total);
            out.extend_from_slice(b"glTF");
            out.extend_from_slice(&2u32.to_le_bytes());
            out.extend_from_slice(&total32.to_le_bytes());
            out.extend_from_slice(&(text.len() as u32).to_le_bytes());
            out.extend_from_slice(b"JSON");
            out.extend_from_slice(&text);
            if !bin.is_empty() {
                out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
                out.extend_from_slice(b"BIN\0");
                out.extend_from_slice(bin);
            }
            Ok(out)
        }
        Container::Gltf => {
            let mut root = root.clone();
            if let Some(b) = root.buffers.first_mut() {
                b.uri = Some(format!(
                    "data:application/octet-stream;base64,{}",
                    base64(bin)
                ));
            }
            let mut text = root.to_vec_pretty()?;
            text.push(b'\n');
            Ok(text)
        }
    }
}

/// Standard base64 with padding (RFC 4648), for the `data:` URI.
fn base64(bytes: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for c in bytes.chunks(3) {
        let n = (c[0] as u32) << 16
            | (*c.get(1).unwrap_or(&0) as u32) << 8
            | *c.get(2).unwrap_or(&0) as u32;
        for k in 0..4 {
            if k <= c.len() {
                s.push(A[(n >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                s.push('=');
            }
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_rfc_4648_vectors() {
        for (i, o) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64(i.as_bytes()), o, "{i}");
        }
    }
}
