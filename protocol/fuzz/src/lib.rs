//! What the fuzz targets share.

use serde::ser::{Serialize, SerializeTuple, Serializer};

/// Bytes serialised as themselves (a postcard tuple of u8: no length prefix), so a target can
/// wrap the fuzzer's bytes as a message body in a valid frame or datagram.
pub struct Raw<'a>(pub &'a [u8]);

impl Serialize for Raw<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut t = s.serialize_tuple(self.0.len())?;
        for b in self.0 {
            t.serialize_element(b)?;
        }
        t.end()
    }
}
