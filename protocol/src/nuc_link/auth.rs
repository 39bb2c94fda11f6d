//! The authenticated datagram of the host ↔ NUC link (`protocol/README.md` §11).
//!
//! ```text
//! covered  = version (0x02) ‖ postcard(message)
//! tag      = HMAC-SHA256(K, direction ‖ covered)[..16]     direction: 0x01 host→NUC, 0x02 NUC→host
//! body     = covered ‖ tag
//! datagram = COBS(body ‖ crc32c(body) as u32 LE) ‖ 0x00
//! ```
//!
//! `K` is chosen by the message's variant index, the byte after the version: `Hello` (index 0,
//! either direction) uses the *hello key*, every other message the *session key*:
//!
//! ```text
//! hello key   = HMAC-SHA256(PSK, "avp-nuc hello")
//! session key = HMAC-SHA256(PSK, "avp-nuc session" ‖ host_nonce ‖ nuc_nonce)
//! ```
//!
//! with `PSK` the 32-byte pre-shared key and the nonces those of the hellos that opened the
//! session. The CRC stays, so a line error is told apart from a forgery ([`FrameError::BadCrc`]
//! vs [`BadMac`]); the MAC is checked before the message is parsed, and compared in constant
//! time.

use hmac::{Hmac, Mac};
use serde::de::DeserializeOwned;
use serde::Serialize;
use sha2::Sha256;

use super::{Nonce, MAX_DATAGRAM, MIN_BODY, NUC_LINK_VERSION, TAG_LEN};
use crate::framing::{EncodeError, FrameError, CRC32C, CRC_LEN};

/// `N` bytes from the operating system's random source (`/dev/urandom`): nonces and keys.
#[cfg(feature = "std")]
pub fn random_bytes<const N: usize>() -> std::io::Result<[u8; N]> {
    use std::io::Read;
    let mut out = [0u8; N];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut out)?;
    Ok(out)
}

/// Bytes of the pre-shared key.
pub const KEY_LEN: usize = 32;

/// Which way a datagram travels: the first byte of the MAC input, so a datagram cannot be
/// reflected back to its sender as if the other side had sent it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Direction {
    /// Host → NUC (`0x01`).
    HostToNuc = 1,
    /// NUC → host (`0x02`).
    NucToHost = 2,
}

/// The pre-shared key: 32 bytes, written in its file as 64 hexadecimal digits.
#[derive(Clone, PartialEq, Eq)]
pub struct Psk([u8; KEY_LEN]);

impl core::fmt::Debug for Psk {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str("Psk(..)")
    }
}

/// Why a key file's text is not a key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum KeyParseError {
    /// Not 64 hexadecimal digits (surrounding whitespace is allowed).
    #[error("the key must be 64 hexadecimal digits (32 bytes), e.g. from `openssl rand -hex 32`")]
    NotHex,
    /// All zero: surely not a generated key.
    #[error("the key is all zeros")]
    Zero,
}

impl Psk {
    /// A key from its bytes.
    pub const fn from_bytes(bytes: [u8; KEY_LEN]) -> Self {
        Self(bytes)
    }

    /// Parses a key file's text: 64 hex digits, whitespace around them ignored.
    pub fn parse_hex(text: &str) -> Result<Self, KeyParseError> {
        let text = text.trim();
        if text.len() != 2 * KEY_LEN || !text.is_ascii() {
            return Err(KeyParseError::NotHex);
        }
        let mut key = [0u8; KEY_LEN];
        for (k, pair) in key.iter_mut().zip(text.as_bytes().chunks_exact(2)) {
            let digit = |c: u8| (c as char).to_digit(16).ok_or(KeyParseError::NotHex);
            *k = (digit(pair[0])? * 16 + digit(pair[1])?) as u8;
        }
        if key == [0; KEY_LEN] {
            return Err(KeyParseError::Zero);
        }
        Ok(Self(key))
    }

    /// The key both hellos are authenticated with.
    pub fn hello_key(&self) -> MacKey {
        MacKey::new(&self.derive(b"avp-nuc hello", &[], &[]))
    }

    /// The key of the session the two nonces opened.
    pub fn session_key(&self, host_nonce: &Nonce, nuc_nonce: &Nonce) -> MacKey {
        MacKey::new(&self.derive(b"avp-nuc session", host_nonce, nuc_nonce))
    }

    fn derive(&self, label: &[u8], a: &[u8], b: &[u8]) -> [u8; 32] {
        let mut mac = <Hmac<Sha256> as Mac>::new_from_slice(&self.0).expect("HMAC takes any key");
        mac.update(label);
        mac.update(a);
        mac.update(b);
        mac.finalize().into_bytes().into()
    }
}

/// A derived key, ready to tag (HMAC's inner and outer pads already absorbed).
#[derive(Clone)]
pub struct MacKey(Hmac<Sha256>);

impl core::fmt::Debug for MacKey {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str("MacKey(..)")
    }
}

impl MacKey {
    fn new(key: &[u8; 32]) -> Self {
        Self(<Hmac<Sha256> as Mac>::new_from_slice(key).expect("HMAC takes any key"))
    }

    fn mac(&self, dir: Direction, covered: &[u8]) -> Hmac<Sha256> {
        let mut mac = self.0.clone();
        mac.update(&[dir as u8]);
        mac.update(covered);
        mac
    }

    /// The 16-byte tag of `covered` (version ‖ postcard) sent in direction `dir`.
    pub fn tag(&self, dir: Direction, covered: &[u8]) -> [u8; TAG_LEN] {
        let full = self.mac(dir, covered).finalize().into_bytes();
        let mut tag = [0u8; TAG_LEN];
        tag.copy_from_slice(&full[..TAG_LEN]);
        tag
    }

    /// Whether `tag` is right, compared in constant time.
    pub fn verify(&self, dir: Direction, covered: &[u8], tag: &[u8; TAG_LEN]) -> bool {
        self.mac(dir, covered).verify_truncated_left(tag).is_ok()
    }
}

/// The MAC did not verify: the sender lacks the key, or the datagram belongs to another
/// session or direction, or it was altered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("datagram not authenticated (bad MAC)")]
pub struct BadMac;

/// Encodes `msg` as one authenticated datagram, delimiter included; returns its length.
///
/// `key` must be the hello key for a `Hello` and the session key for anything else
/// ([`Opened::is_hello`] is how the receiver chooses).
pub fn seal<M: Serialize + ?Sized>(
    msg: &M,
    dir: Direction,
    key: &MacKey,
    out: &mut [u8],
) -> Result<usize, EncodeError> {
    let mut body = [0u8; MAX_DATAGRAM];
    body[0] = NUC_LINK_VERSION;
    let n = postcard::to_slice(msg, &mut body[1..MAX_DATAGRAM - TAG_LEN - CRC_LEN])
        .map_err(|e| match e {
            postcard::Error::SerializeBufferFull => EncodeError::BufferTooSmall,
            _ => EncodeError::Unserializable,
        })?
        .len();
    let covered = 1 + n;
    let tag = key.tag(dir, &body[..covered]);
    body[covered..covered + TAG_LEN].copy_from_slice(&tag);
    let crc_at = covered + TAG_LEN;
    let crc = CRC32C.checksum(&body[..crc_at]);
    body[crc_at..crc_at + CRC_LEN].copy_from_slice(&crc.to_le_bytes());
    let body = &body[..crc_at + CRC_LEN];
    if out.len() < cobs::max_encoding_length(body.len()) + 1 {
        return Err(EncodeError::BufferTooSmall);
    }
    let len = cobs::encode(body, out);
    out[len] = 0;
    Ok(len + 1)
}

/// A datagram whose framing, CRC and version are right, its MAC not checked yet.
#[derive(Debug)]
pub struct Opened<'a> {
    covered: &'a [u8],
    tag: [u8; TAG_LEN],
}

/// A datagram whose MAC verified: now it may be parsed.
#[derive(Debug)]
pub struct Verified<'a> {
    covered: &'a [u8],
}

/// Unframes one datagram (its trailing `0x00` optional), in place: COBS, length, CRC, version.
/// A datagram holding anything but one frame is [`FrameError::Cobs`].
pub fn open(datagram: &mut [u8]) -> Result<Opened<'_>, FrameError> {
    let len = match datagram.last() {
        Some(0) => datagram.len() - 1,
        Some(_) => datagram.len(),
        None => return Err(FrameError::Truncated),
    };
    let frame = &mut datagram[..len];
    if frame.len() > MAX_DATAGRAM {
        return Err(FrameError::Oversize);
    }
    // The COBS decoder stops at a zero; a zero before the end means a second frame or garbage.
    if frame.contains(&0) {
        return Err(FrameError::Cobs);
    }
    let len = cobs::decode_in_place(frame).map_err(|_| FrameError::Cobs)?;
    let body = frame.get(..len).ok_or(FrameError::Cobs)?;
    if body.len() < MIN_BODY {
        return Err(FrameError::Truncated);
    }
    let (signed, crc) = body.split_at(body.len() - CRC_LEN);
    if CRC32C.checksum(signed) != u32::from_le_bytes([crc[0], crc[1], crc[2], crc[3]]) {
        return Err(FrameError::BadCrc);
    }
    if signed[0] != NUC_LINK_VERSION {
        return Err(FrameError::UnknownVersion(signed[0]));
    }
    let (covered, tag) = signed.split_at(signed.len() - TAG_LEN);
    Ok(Opened {
        covered,
        tag: tag.try_into().expect("TAG_LEN bytes"),
    })
}

impl<'a> Opened<'a> {
    /// Whether the message is a `Hello` (variant index 0, either direction): it is
    /// authenticated with the hello key, everything else with the session key.
    pub fn is_hello(&self) -> bool {
        self.covered.get(1) == Some(&0)
    }

    /// Checks the MAC with `key` for direction `dir`.
    pub fn verify(&self, key: &MacKey, dir: Direction) -> Result<Verified<'a>, BadMac> {
        if key.verify(dir, self.covered, &self.tag) {
            Ok(Verified {
                covered: self.covered,
            })
        } else {
            Err(BadMac)
        }
    }
}

impl Verified<'_> {
    /// Parses the message: exactly one, no bytes left over, else [`FrameError::Malformed`].
    pub fn decode<M: DeserializeOwned>(&self) -> Result<M, FrameError> {
        match postcard::take_from_bytes::<M>(&self.covered[1..]) {
            Ok((msg, [])) => Ok(msg),
            _ => Err(FrameError::Malformed),
        }
    }
}

/// Why [`open_with`] refused a datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum OpenError {
    /// Framing, CRC, version or message.
    #[error(transparent)]
    Frame(#[from] FrameError),
    /// The MAC did not verify.
    #[error(transparent)]
    BadMac(#[from] BadMac),
}

/// [`open`], verify with the hello key for a `Hello` and the session key otherwise (`None`:
/// no session, so only a hello can verify), and parse.
pub fn open_with<M: DeserializeOwned>(
    datagram: &mut [u8],
    dir: Direction,
    hello_key: &MacKey,
    session_key: Option<&MacKey>,
) -> Result<M, OpenError> {
    let opened = open(datagram)?;
    let key = if opened.is_hello() {
        hello_key
    } else {
        session_key.ok_or(BadMac)?
    };
    Ok(opened.verify(key, dir)?.decode()?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nuc_link::{Hold, HostHello, HostToNuc, NucToHost, HOST_TO_NUC_MAX_WIRE};

    fn psk() -> Psk {
        Psk::from_bytes(core::array::from_fn(|i| i as u8))
    }

    fn hold(seq: u32) -> HostToNuc {
        HostToNuc::Hold(Hold { seq, t_host_us: 7 })
    }

    #[test]
    fn key_text_parses_and_bad_text_is_refused() {
        let hex = "000102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f\n";
        assert_eq!(Psk::parse_hex(hex).unwrap(), psk());
        assert_eq!(Psk::parse_hex(&hex[..62]), Err(KeyParseError::NotHex));
        assert_eq!(
            Psk::parse_hex(&hex.replace('0', "g")),
            Err(KeyParseError::NotHex)
        );
        assert_eq!(Psk::parse_hex(&"0".repeat(64)), Err(KeyParseError::Zero));
    }

    #[test]
    fn session_datagram_round_trips_and_other_keys_fail() {
        let (a, b) = ([1u8; 16], [2u8; 16]);
        let key = psk().session_key(&a, &b);
        let mut buf = [0u8; HOST_TO_NUC_MAX_WIRE];
        let n = seal(&hold(5), Direction::HostToNuc, &key, &mut buf).unwrap();
        let mut w = buf;
        let got: HostToNuc = open_with(
            &mut w[..n],
            Direction::HostToNuc,
            &psk().hello_key(),
            Some(&key),
        )
        .unwrap();
        assert_eq!(got, hold(5));
        // Another session, another direction, the hello key, another PSK, no session: refused.
        let other = psk().session_key(&a, &[3u8; 16]);
        let wrong_psk = Psk::from_bytes([9; 32]).session_key(&a, &b);
        for k in [&other, &wrong_psk] {
            let mut w = buf;
            assert!(open(&mut w[..n])
                .unwrap()
                .verify(k, Direction::HostToNuc)
                .is_err());
        }
        let mut w = buf;
        assert!(open(&mut w[..n])
            .unwrap()
            .verify(&key, Direction::NucToHost)
            .is_err());
        let mut w = buf;
        let r = open_with::<HostToNuc>(&mut w[..n], Direction::HostToNuc, &key, None);
        assert_eq!(r, Err(OpenError::BadMac(BadMac)));
        // One flipped bit of the tag with a recomputed CRC: framing fine, MAC not.
        let mut w = buf;
        let len = cobs::decode_in_place(&mut w[..n - 1]).unwrap();
        w[len - CRC_LEN - 1] ^= 1;
        let crc = CRC32C.checksum(&w[..len - CRC_LEN]).to_le_bytes();
        w[len - CRC_LEN..len].copy_from_slice(&crc);
        let mut re = [0u8; HOST_TO_NUC_MAX_WIRE];
        let m = cobs::encode(&w[..len], &mut re);
        assert!(open(&mut re[..m])
            .unwrap()
            .verify(&key, Direction::HostToNuc)
            .is_err());
    }

    #[test]
    fn hellos_use_the_hello_key_and_old_versions_are_refused() {
        let hello = HostToNuc::Hello(HostHello {
            protocol_version: NUC_LINK_VERSION,
            t_host_us: 1,
            host_nonce: [4; 16],
        });
        let mut buf = [0u8; HOST_TO_NUC_MAX_WIRE];
        let n = seal(&hello, Direction::HostToNuc, &psk().hello_key(), &mut buf).unwrap();
        let mut w = buf;
        assert!(open(&mut w[..n]).unwrap().is_hello());
        let mut w = buf;
        let got: HostToNuc =
            open_with(&mut w[..n], Direction::HostToNuc, &psk().hello_key(), None).unwrap();
        assert_eq!(got, hello);
        // A version 1 datagram (the unauthenticated link) is refused before any MAC.
        let mut old = [0u8; 64];
        let n = crate::encode(
            &HostToNuc::Bye(Hold {
                seq: 1,
                t_host_us: 0,
            }),
            &mut old,
        )
        .unwrap();
        assert!(matches!(
            open(&mut old[..n]),
            Err(FrameError::UnknownVersion(1)) | Err(FrameError::Truncated)
        ));
        let _ = NucToHost::State;
    }
}
