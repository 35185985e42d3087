//! A minimal PNG encoder: 8-bit RGB, or 8-bit indexed colour when the image
//! has at most 256 distinct colours (plots usually do, and it takes a third
//! of the bytes). The image data is zlib-wrapped in *stored* (uncompressed)
//! deflate blocks, so no compressor is needed: each row is a filter byte (0,
//! none) and its pixels; the zlib stream ends with the data's Adler-32; every
//! chunk ends with the CRC-32 of its type and data (PNG specification,
//! sections 5 and 10; RFC 1950 and 1951).

use std::collections::HashMap;

/// The eight bytes every PNG file starts with.
pub const SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a];

/// Largest payload of one stored deflate block.
const STORED_MAX: usize = 65535;

/// CRC-32 (IEEE 802.3, reflected polynomial 0xedb88320), table by byte.
const CRC_TABLE: [u32; 256] = {
    let mut table = [0u32; 256];
    let mut n = 0;
    while n < 256 {
        let mut c = n as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 == 1 {
                0xedb8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
            k += 1;
        }
        table[n] = c;
        n += 1;
    }
    table
};

/// CRC-32 of `data` continued from `crc` (start from 0).
pub fn crc32_update(crc: u32, data: &[u8]) -> u32 {
    let mut c = !crc;
    for &b in data {
        c = CRC_TABLE[((c ^ b as u32) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}

pub fn crc32(data: &[u8]) -> u32 {
    crc32_update(0, data)
}

/// Adler-32 of `data` (RFC 1950).
pub fn adler32(data: &[u8]) -> u32 {
    const MOD: u32 = 65521;
    let (mut a, mut b) = (1u32, 0u32);
    // 5552 bytes is the most that can be summed before `b` could overflow.
    for chunk in data.chunks(5552) {
        for &x in chunk {
            a += x as u32;
            b += a;
        }
        a %= MOD;
        b %= MOD;
    }
    (b << 16) | a
}

/// `data` as a zlib stream of stored deflate blocks.
pub fn zlib_stored(data: &[u8]) -> Vec<u8> {
    let blocks = data.len().div_ceil(STORED_MAX).max(1);
    let mut out = Vec::with_capacity(data.len() + 5 * blocks + 6);
    // CMF: deflate, 32 KiB window; FLG: no dictionary, check bits so that
    // (CMF * 256 + FLG) % 31 == 0.
    out.extend_from_slice(&[0x78, 0x01]);
    let mut chunks = data.chunks(STORED_MAX).peekable();
    if chunks.peek().is_none() {
        out.extend_from_slice(&[0x01, 0x00, 0x00, 0xff, 0xff]);
    }
    while let Some(chunk) = chunks.next() {
        // BFINAL in bit 0, BTYPE 00 (stored) in bits 1-2, then padding to the byte.
        out.push(chunks.peek().is_none() as u8);
        let len = chunk.len() as u16;
        out.extend_from_slice(&len.to_le_bytes());
        out.extend_from_slice(&(!len).to_le_bytes());
        out.extend_from_slice(chunk);
    }
    out.extend_from_slice(&adler32(data).to_be_bytes());
    out
}

fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    out.extend_from_slice(kind);
    out.extend_from_slice(data);
    out.extend_from_slice(&crc32_update(crc32(kind), data).to_be_bytes());
}

/// A PNG of `width` x `height` pixels given row by row, top first.
pub fn encode(width: u32, height: u32, pixels: &[[u8; 3]]) -> Vec<u8> {
    assert_eq!(
        pixels.len(),
        width as usize * height as usize,
        "pixel count is width x height"
    );
    let mut palette: HashMap<[u8; 3], u8> = HashMap::new();
    let mut indexed = true;
    for p in pixels {
        if !palette.contains_key(p) {
            if palette.len() == 256 {
                indexed = false;
                break;
            }
            let i = palette.len() as u8;
            palette.insert(*p, i);
        }
    }
    let bpp = if indexed { 1 } else { 3 };
    let mut raw = Vec::with_capacity(height as usize * (1 + width as usize * bpp));
    for row in pixels.chunks(width.max(1) as usize) {
        raw.push(0); // filter: none
        for p in row {
            if indexed {
                raw.push(palette[p]);
            } else {
                raw.extend_from_slice(p);
            }
        }
    }

    let mut out = SIGNATURE.to_vec();
    let mut ihdr = Vec::with_capacity(13);
    ihdr.extend_from_slice(&width.to_be_bytes());
    ihdr.extend_from_slice(&height.to_be_bytes());
    // Bit depth 8; colour type 3 (indexed) or 2 (RGB); deflate; filter
    // method 0; no interlace.
    ihdr.extend_from_slice(&[8, if indexed { 3 } else { 2 }, 0, 0, 0]);
    chunk(&mut out, b"IHDR", &ihdr);
    if indexed {
        let mut plte = vec![0u8; 3 * palette.len()];
        for (c, &i) in &palette {
            plte[3 * i as usize..3 * i as usize + 3].copy_from_slice(c);
        }
        chunk(&mut out, b"PLTE", &plte);
    }
    chunk(&mut out, b"IDAT", &zlib_stored(&raw));
    chunk(&mut out, b"IEND", &[]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checksums_match_their_reference_values() {
        // The check values of both specifications' test string.
        assert_eq!(crc32(b"123456789"), 0xcbf4_3926);
        assert_eq!(crc32(b""), 0);
        assert_eq!(crc32_update(crc32(b"1234"), b"56789"), 0xcbf4_3926);
        assert_eq!(adler32(b"Wikipedia"), 0x11e6_0398);
        assert_eq!(adler32(b""), 1);
        // Long enough to wrap the modulus many times.
        let big: Vec<u8> = (0..200_000u32).map(|i| (i * 7 % 256) as u8).collect();
        let (mut a, mut b) = (1u64, 0u64);
        for &x in &big {
            a = (a + x as u64) % 65521;
            b = (b + a) % 65521;
        }
        assert_eq!(adler32(&big), ((b << 16) | a) as u32);
    }

    #[test]
    fn stored_blocks_split_at_65535_bytes() {
        let data = vec![7u8; 2 * STORED_MAX + 10];
        let z = zlib_stored(&data);
        assert_eq!(z.len(), 2 + 3 * 5 + data.len() + 4);
        assert_eq!(&z[..2], &[0x78, 0x01]);
        assert_eq!((0x78u32 * 256 + 0x01) % 31, 0);
        // First block: not final, 65535 bytes.
        assert_eq!(&z[2..7], &[0x00, 0xff, 0xff, 0x00, 0x00]);
        // Last block: final, 10 bytes.
        let last = 2 + 2 * (5 + STORED_MAX);
        assert_eq!(&z[last..last + 5], &[0x01, 10, 0, !10u8, 0xff]);
        assert_eq!(
            zlib_stored(&[]),
            [0x78, 0x01, 1, 0, 0, 0xff, 0xff, 0, 0, 0, 1]
        );
    }

    #[test]
    fn indexed_when_few_colours_rgb_otherwise() {
        let two = vec![[255, 0, 0], [0, 0, 255]];
        let png = encode(2, 1, &two);
        assert_eq!(&png[..8], &SIGNATURE);
        assert_eq!(png[8 + 8 + 9], 3, "colour type of IHDR");
        let many: Vec<[u8; 3]> = (0..300u32).map(|i| [i as u8, (i >> 8) as u8, 0]).collect();
        let png = encode(30, 10, &many);
        assert_eq!(png[8 + 8 + 9], 2);
    }
}
