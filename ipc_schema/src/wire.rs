//! The messages as bytes, for carrying them off the shared memory (between hosts).
//!
//! Every `#[repr(C)]` message of this crate whose every byte belongs to a field (no padding) and
//! whose every bit pattern is a value (integers and floats only) is [`Plain`]: [`as_bytes`] views
//! it as its bytes, [`from_bytes`] reads one back from exactly that many. What comes out is
//! unchecked, as a message read from shared memory is: the receiver validates it with the same
//! function it uses for local messages ([`crate::RolloutLayout::validate`],
//! [`crate::EpisodeStat::validate`], [`crate::weights::validate_weights`], …).
//!
//! A payload of `f32`s crosses as its bytes too ([`f32_bytes`], [`f32s_from_bytes`]), in the
//! byte order of the sender: both ends of a bridge must have the same one (every platform
//! sitecrew builds for is little-endian).

use crate::{ChunkHeader, Control, EpisodeStat, Heartbeat, WeightsHeader};

/// A message type that is its bytes: `#[repr(C)]`, no padding, integer and float fields only.
///
/// # Safety
/// Implement it only for such types; the tests below check each one's size against the sum of
/// its fields' sizes.
pub unsafe trait Plain: Copy + 'static {}

// SAFETY: each is `#[repr(C)]` of u32/u64/f32 fields and arrays of them, without padding (see
// the tests).
unsafe impl Plain for ChunkHeader {}
unsafe impl Plain for EpisodeStat {}
unsafe impl Plain for WeightsHeader {}
unsafe impl Plain for Control {}
unsafe impl Plain for Heartbeat {}

/// The bytes of `value`.
pub fn as_bytes<T: Plain>(value: &T) -> &[u8] {
    // SAFETY: `T: Plain` has no padding, so all `size_of::<T>()` bytes are initialized.
    unsafe { std::slice::from_raw_parts((value as *const T).cast::<u8>(), size_of::<T>()) }
}

/// A `T` read from exactly `size_of::<T>()` bytes; `None` for any other length.
pub fn from_bytes<T: Plain>(bytes: &[u8]) -> Option<T> {
    if bytes.len() != size_of::<T>() {
        return None;
    }
    // SAFETY: the length is right, every bit pattern is a valid `T`, and the read is unaligned.
    Some(unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<T>()) })
}

/// A frame of a `T` followed by a payload: the `T` and the payload's bytes; `None` when the frame
/// is shorter than a `T`.
pub fn split<T: Plain>(frame: &[u8]) -> Option<(T, &[u8])> {
    let n = size_of::<T>();
    if frame.len() < n {
        return None;
    }
    Some((from_bytes::<T>(&frame[..n])?, &frame[n..]))
}

/// [`split`] for a frame that arrived in pieces (a network buffer's slices, in order): the `T`,
/// read across pieces where it must be, and the payload's pieces, borrowed.
pub fn split_parts<'a, T: Plain>(parts: &[&'a [u8]]) -> Option<(T, Vec<&'a [u8]>)> {
    let n = size_of::<T>();
    let mut head = Vec::with_capacity(n);
    let mut rest = Vec::with_capacity(parts.len());
    for part in parts {
        let take = (n - head.len()).min(part.len());
        head.extend_from_slice(&part[..take]);
        if take < part.len() {
            rest.push(&part[take..]);
        }
    }
    Some((from_bytes::<T>(&head)?, rest))
}

/// The bytes of a float payload.
pub fn f32_bytes(values: &[f32]) -> &[u8] {
    // SAFETY: f32 has no padding; u8 has alignment 1.
    unsafe { std::slice::from_raw_parts(values.as_ptr().cast::<u8>(), std::mem::size_of_val(values)) }
}

/// Copies a float payload's bytes into `out`; false (and `out` untouched) unless `bytes` holds
/// exactly `out.len()` floats.
pub fn f32s_from_bytes(bytes: &[u8], out: &mut [f32]) -> bool {
    f32s_from_parts(&[bytes], out)
}

/// [`f32s_from_bytes`] for a payload that arrived in pieces (a network buffer's slices), copied
/// in order; false (and `out` untouched) unless the pieces hold exactly `out.len()` floats.
pub fn f32s_from_parts(parts: &[&[u8]], out: &mut [f32]) -> bool {
    if parts.iter().map(|p| p.len()).sum::<usize>() != std::mem::size_of_val(out) {
        return false;
    }
    let mut at = out.as_mut_ptr().cast::<u8>();
    for part in parts {
        // SAFETY: the parts' lengths sum to `out`'s size in bytes, so every write stays in `out`;
        // every bit pattern is an f32; the regions do not overlap.
        unsafe {
            std::ptr::copy_nonoverlapping(part.as_ptr(), at, part.len());
            at = at.add(part.len());
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ModelDims, RolloutDims};

    /// Destructures a default `$ty` naming every field (no `..`: a field added later fails to
    /// compile here until it is listed) and sums the fields' sizes.
    macro_rules! fields_size {
        ($ty:ident { $($f:ident),+ $(,)? }) => {{
            let $ty { $($f),+ } = $ty::default();
            0 $(+ std::mem::size_of_val(&$f))+
        }};
    }

    #[test]
    fn every_plain_message_is_all_fields() {
        assert_eq!(
            fields_size!(RolloutDims { steps, envs, robots, obs, state, choices, drive, terms }),
            size_of::<RolloutDims>()
        );
        assert_eq!(
            fields_size!(ChunkHeader {
                schema_version,
                actor_id,
                incarnation,
                flags,
                seq,
                policy_version_min,
                policy_version_max,
                payload_len,
                layout_hash,
                dims
            }),
            size_of::<ChunkHeader>()
        );
        assert_eq!(fields_size!(ModelDims { obs, state, hidden, choices, drive }), size_of::<ModelDims>());
        assert_eq!(
            fields_size!(WeightsHeader {
                schema_version,
                flags,
                version,
                layout_hash,
                len,
                published_unix_ns,
                dims,
                reserved
            }),
            size_of::<WeightsHeader>()
        );
        assert_eq!(fields_size!(Control { schema_version, command, seq, target, reserved }), size_of::<Control>());
        assert_eq!(
            fields_size!(Heartbeat {
                schema_version,
                role,
                id,
                incarnation,
                pid,
                state,
                policy_version,
                version_since_unix_ns,
                sent_unix_ns,
                chunks,
                samples,
                count,
                samples_per_s,
                lag_mean,
                lag_max,
                reserved
            }),
            size_of::<Heartbeat>()
        );
        assert_eq!(
            fields_size!(EpisodeStat {
                schema_version,
                actor_id,
                incarnation,
                env,
                success,
                end_reason,
                n_robots,
                n_terms,
                steps,
                tasks_done,
                tasks_total,
                wrong_order,
                no_task,
                collisions,
                protective_stops,
                policy_version,
                episode,
                makespan_s,
                duration_s,
                distance_m,
                distance_ratio,
                idle_fraction,
                team_return,
                returns
            }),
            size_of::<EpisodeStat>()
        );
    }

    #[test]
    fn bytes_round_trip_and_wrong_lengths_are_refused() {
        let c = Control { schema_version: 7, command: 1, seq: 42, target: u32::MAX, reserved: 0 };
        let b = as_bytes(&c).to_vec();
        assert_eq!(b.len(), 24);
        assert_eq!(from_bytes::<Control>(&b), Some(c));
        assert_eq!(from_bytes::<Control>(&b[..23]), None);
        assert_eq!(from_bytes::<Control>(&[b.as_slice(), &[0]].concat()), None);

        assert!(split::<Control>(&b[..23]).is_none());
        let framed = [b.as_slice(), &[1, 2, 3, 4]].concat();
        assert_eq!(split::<Control>(&framed), Some((c, &[1u8, 2, 3, 4][..])));
        // In pieces, the header cut in two and the payload split.
        let pieces: [&[u8]; 4] = [&framed[..7], &framed[7..24], &framed[24..26], &framed[26..]];
        assert_eq!(split_parts::<Control>(&pieces), Some((c, vec![&[1u8, 2][..], &[3, 4][..]])));
        assert_eq!(split_parts::<Control>(&[&framed[..24]]), Some((c, vec![])));
        assert_eq!(split_parts::<Control>(&[&framed[..10], &framed[10..23]]), None);

        let xs = [1.5f32, -0.0, f32::NAN, 3.0];
        let mut out = [0.0f32; 4];
        assert!(f32s_from_bytes(f32_bytes(&xs), &mut out));
        assert_eq!(out[0], 1.5);
        assert!(out[2].is_nan());
        let mut short = [9.0f32; 3];
        assert!(!f32s_from_bytes(f32_bytes(&xs), &mut short));
        assert_eq!(short, [9.0; 3]);
        // In pieces, split inside a float: the same floats; pieces of the wrong total leave `out`.
        let bytes = f32_bytes(&xs);
        let mut pieces = [0.0f32; 4];
        assert!(f32s_from_parts(&[&bytes[..5], &[], &bytes[5..11], &bytes[11..]], &mut pieces));
        assert_eq!(pieces.map(f32::to_bits), xs.map(f32::to_bits));
        assert!(!f32s_from_parts(&[&bytes[..5], &bytes[6..]], &mut short));
        assert!(!f32s_from_parts(&[bytes, &[0]], &mut out));
        assert_eq!(short, [9.0; 3]);
    }
}
