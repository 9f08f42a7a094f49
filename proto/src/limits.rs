//! How large a message may grow when it is decoded, checked on its bytes before it is
//! decoded. The wire size alone bounds nothing useful: protobuf's empty sub-messages
//! cost two bytes on the wire and a whole struct in memory (an empty `StepRecord` is
//! about 60× its wire size), so a batch within the wire limit could still take
//! gigabytes. Every decoder of untrusted `RecordBatch` bytes (the gRPC server's codec,
//! the shared-memory ingest) asks [`decoded_size`] first and refuses beyond
//! [`MAX_DECODED_BYTES`] or [`MAX_DECODE_RATIO`] × the wire size.

use crate::v1;

/// The most a `RecordBatch` may take in memory once decoded.
pub const MAX_DECODED_BYTES: usize = 64 << 20;

/// The most a `RecordBatch` may grow by decoding: honest batches (records of tens of
/// bytes or more) grow by less than 6×.
pub const MAX_DECODE_RATIO: usize = 16;

/// Why bytes would decode to too much.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TooLargeDecoded {
    /// The wire size.
    pub wire: usize,
    /// The estimated decoded size.
    pub decoded: usize,
    /// The limit it exceeds.
    pub limit: usize,
}

impl std::fmt::Display for TooLargeDecoded {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} bytes would decode to about {} bytes, above the limit of {} bytes",
            self.wire, self.decoded, self.limit
        )
    }
}

impl std::error::Error for TooLargeDecoded {}

/// Refuses `RecordBatch` bytes that would decode to more than the limits allow.
pub fn check_record_batch(bytes: &[u8]) -> Result<(), TooLargeDecoded> {
    let decoded = decoded_size(bytes);
    let limit = MAX_DECODED_BYTES.min(MAX_DECODE_RATIO * bytes.len() + 4096);
    if decoded > limit {
        return Err(TooLargeDecoded {
            wire: bytes.len(),
            decoded,
            limit,
        });
    }
    Ok(())
}

/// An upper estimate of the memory `RecordBatch` bytes decode to: each record and each
/// packet one struct, each number and byte at most twice its wire size (vectors grow
/// by doubling). Malformed bytes end the walk; the decoder then refuses them.
pub fn decoded_size(bytes: &[u8]) -> usize {
    let mut total = std::mem::size_of::<v1::RecordBatch>() + 2 * bytes.len();
    // RecordBatch.records = 4 → StepRecord.packets = 4.
    for record in fields(bytes).filter_map(|f| f.sub(4)) {
        total += std::mem::size_of::<v1::StepRecord>();
        let packets = fields(record).filter_map(|f| f.sub(4)).count();
        total += packets * std::mem::size_of::<v1::Packet>();
    }
    total
}

/// One field of a message on the wire.
#[derive(Debug, Clone, Copy)]
struct Field<'a> {
    number: u64,
    /// The payload of a length-delimited field.
    payload: Option<&'a [u8]>,
}

impl<'a> Field<'a> {
    /// The payload when this is length-delimited field `number`.
    fn sub(self, number: u64) -> Option<&'a [u8]> {
        (self.number == number).then_some(self.payload).flatten()
    }
}

fn varint(bytes: &[u8], at: &mut usize) -> Option<u64> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let b = *bytes.get(*at)?;
        *at += 1;
        v |= u64::from(b & 0x7f) << shift;
        if b & 0x80 == 0 {
            return Some(v);
        }
    }
    None
}

/// The fields of a message's bytes, until the end or the first malformed one.
fn fields(bytes: &[u8]) -> impl Iterator<Item = Field<'_>> {
    let mut at = 0usize;
    std::iter::from_fn(move || {
        let key = varint(bytes, &mut at)?;
        let (number, wire_type) = (key >> 3, key & 7);
        let payload = match wire_type {
            0 => {
                varint(bytes, &mut at)?;
                None
            }
            1 => {
                at = at.checked_add(8).filter(|e| *e <= bytes.len())?;
                None
            }
            2 => {
                let len = usize::try_from(varint(bytes, &mut at)?).ok()?;
                let end = at.checked_add(len).filter(|e| *e <= bytes.len())?;
                let p = &bytes[at..end];
                at = end;
                Some(p)
            }
            5 => {
                at = at.checked_add(4).filter(|e| *e <= bytes.len())?;
                None
            }
            _ => return None,
        };
        Some(Field { number, payload })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    fn record(packets: usize, obs: usize) -> v1::StepRecord {
        v1::StepRecord {
            key: Some(v1::EpisodeKey {
                actor_id: 1,
                env_id: 2,
                episode_id: 3,
            }),
            step: 7,
            action: vec![0.5],
            packets: (0..packets)
                .map(|i| v1::Packet {
                    origin_step: i as u64,
                    sensed_at_ns: 123_456_789,
                    obs: vec![0.25; obs],
                    reward: 1.0,
                })
                .collect(),
            delay: 2,
            ..Default::default()
        }
    }

    #[test]
    fn honest_batches_pass_and_empty_record_floods_are_refused() {
        // The smallest honest records: no packet (the start region), one packet of a
        // 4-wide observation (InvertedPendulum), a flush of several.
        for (packets, obs) in [(0, 4), (1, 4), (5, 4), (1, 376)] {
            let batch = v1::RecordBatch {
                run_id: "run".into(),
                records: vec![record(packets, obs); 256],
                ..Default::default()
            };
            let bytes = batch.encode_to_vec();
            let estimate = decoded_size(&bytes);
            assert!(estimate >= 256 * std::mem::size_of::<v1::StepRecord>());
            assert!(
                check_record_batch(&bytes).is_ok(),
                "{packets} × {obs}: {estimate}"
            );
        }
        // 100 000 empty records: 200 kB on the wire, ~60× that in memory.
        let flood = v1::RecordBatch {
            records: vec![v1::StepRecord::default(); 100_000],
            ..Default::default()
        }
        .encode_to_vec();
        let e = check_record_batch(&flood).expect_err("refused");
        assert!(e.decoded > 16 * flood.len(), "{e}");
        // Empty packets inside one record likewise.
        let packets = v1::RecordBatch {
            records: vec![v1::StepRecord {
                packets: vec![v1::Packet::default(); 100_000],
                ..Default::default()
            }],
            ..Default::default()
        }
        .encode_to_vec();
        assert!(check_record_batch(&packets).is_err());
    }

    #[test]
    fn malformed_bytes_end_the_walk_without_panicking() {
        for bytes in [
            &[0xff_u8; 20][..],
            &[0x22, 0xff, 0xff, 0xff, 0xff, 0x0f],
            &[0x22, 0x05, 0x01],
            &[0x0f],
            &[],
        ] {
            let _ = decoded_size(bytes);
            let _ = check_record_batch(bytes);
        }
    }
}
