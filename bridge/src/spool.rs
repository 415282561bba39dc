//! A joined host's spool: a copy of every chunk its bridge sent that the learner has not taken
//! yet, in a file in `/dev/shm` that outlives the bridge process. A bridge started anew — after
//! either side of the link crashed — sends what the spool holds again before anything else, so
//! no chunk is lost with a bridge; the learner recognizes the ones it already had by
//! `(actor, incarnation, seq)` and drops them as resent.
//!
//! Layout: a 32-byte file header (`SCSP`, version, slot length, slots), then `slots` slots of a
//! 16-byte slot header (order, length) and `slot length` bytes. A frame is written before its
//! slot header, so a process killed between the two leaves the slot empty, never half a frame;
//! order 0 is an empty slot, higher orders are newer.
//!
//! The file is mapped: a frame is copied into its slot once, and the link sends it from there
//! ([`Spool::push_parts`] hands back the slot's bytes), so the spool costs no copy of its own.

use std::collections::VecDeque;
use std::fs::{File, OpenOptions};
use std::os::unix::fs::{FileExt, OpenOptionsExt};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{Ordering, fence};

use bytes::Bytes;
use memmap2::MmapRaw;

use crate::error::{BridgeError, Result};

const MAGIC: [u8; 4] = *b"SCSP";
const VERSION: u32 = 1;
const FILE_HEADER: u64 = 32;
const SLOT_HEADER: u64 = 16;

/// The spool file of a joined host's bus `local_run`; the iceoryx2 prefix of that bus starts its
/// name, so a check for a run's leftover files sees it.
pub fn path(local_run: &str) -> Result<PathBuf> {
    let prefix = sitecrew_ipc_schema::run_prefix(local_run)?;
    Ok(Path::new("/dev/shm").join(format!("{prefix}{}", sitecrew_ipc_schema::SPOOL_SUFFIX)))
}

/// Who waits for a spooled frame to be settled: the publisher id and `seq` of its chunk on the
/// joined host's bus (none for a predecessor's frames, whose actors counted them settled when
/// the new bridge connected).
pub type Owner = Option<(u128, u64)>;

/// Frames sent and not yet taken by the learner, oldest first.
#[derive(Debug)]
pub struct Spool {
    file: File,
    /// The whole file, mapped (mapped anew when it grows; a frame's bytes keep their mapping).
    map: Arc<MmapRaw>,
    path: PathBuf,
    slot_len: u64,
    /// Slots holding a frame, with the frame's owner, oldest first.
    held: VecDeque<(u64, Owner)>,
    free: Vec<u64>,
    next_order: u64,
}

impl Spool {
    /// Opens the spool at `path` with `slots` slots for frames of up to `slot_len` bytes, and
    /// returns the frames a predecessor left in it, oldest first (they stay held: send them
    /// again). A spool file that cannot be read as one is reported and started anew.
    pub fn open(path: &Path, slot_len: usize, slots: usize) -> Result<(Self, Vec<Vec<u8>>)> {
        let io = |what: &str, e: std::io::Error| BridgeError::Io(format!("{what} {}: {e}", path.display()));
        let left = match std::fs::read(path) {
            Ok(bytes) => match parse(&bytes) {
                Ok(frames) => frames,
                Err(why) => {
                    tracing::warn!(path = %path.display(), "the spool is unreadable ({why}); starting it anew");
                    Vec::new()
                }
            },
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(e) => return Err(io("read", e)),
        };
        let slots = slots.max(left.len()).max(1) as u64;
        let slot_len = slot_len.max(left.iter().map(Vec::len).max().unwrap_or(0)) as u64;
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .mode(0o600)
            .open(path)
            .map_err(|e| io("create", e))?;
        let mut header = [0u8; FILE_HEADER as usize];
        header[..4].copy_from_slice(&MAGIC);
        header[4..8].copy_from_slice(&VERSION.to_le_bytes());
        header[8..16].copy_from_slice(&slot_len.to_le_bytes());
        header[16..24].copy_from_slice(&slots.to_le_bytes());
        file.write_all_at(&header, 0).map_err(|e| io("write", e))?;
        file.set_len(FILE_HEADER + slots * (SLOT_HEADER + slot_len)).map_err(|e| io("size", e))?;
        let map = Arc::new(MmapRaw::map_raw(&file).map_err(|e| io("map", e))?);
        let mut spool = Spool {
            file,
            map,
            path: path.to_path_buf(),
            slot_len,
            held: VecDeque::new(),
            free: (0..slots).rev().collect(),
            next_order: 1,
        };
        for f in &left {
            spool.push(f, None)?;
        }
        Ok((spool, left))
    }

    /// Frames held.
    pub fn len(&self) -> usize {
        self.held.len()
    }

    /// Whether it holds no frame.
    pub fn is_empty(&self) -> bool {
        self.held.is_empty()
    }

    /// Slots, held and free.
    pub fn capacity(&self) -> usize {
        self.held.len() + self.free.len()
    }

    /// Grows the spool to `slots` slots (a host scaled up): new slots at the end of the file,
    /// the frames held where they are. The file is longer before its header says so, so a
    /// process killed in between leaves a file that reads as the old one or as the new one.
    pub fn grow(&mut self, slots: usize) -> Result<()> {
        let (old, new) = (self.capacity() as u64, slots as u64);
        if new <= old {
            return Ok(());
        }
        let io = |e: std::io::Error| BridgeError::Io(format!("grow {}: {e}", self.path.display()));
        self.file.set_len(FILE_HEADER + new * (SLOT_HEADER + self.slot_len)).map_err(io)?;
        self.map = Arc::new(MmapRaw::map_raw(&self.file).map_err(io)?);
        self.file.write_all_at(&new.to_le_bytes(), 16).map_err(io)?;
        self.free.extend((old..new).rev());
        Ok(())
    }

    /// Keeps a copy of `frame` until [`Spool::settle`] frees it and hands back its `owner`;
    /// returns the copy (see [`Spool::push_parts`]).
    pub fn push(&mut self, frame: &[u8], owner: Owner) -> Result<Bytes> {
        self.push_parts(&[frame], owner)
    }

    /// [`Spool::push`] of the frame made of `parts`, in order (a header and its payload, copied
    /// from where they are). Returns the frame as it lies in its slot, to be sent from there: the
    /// slot is not written again before [`Spool::settle`] frees it, which the bridge does only
    /// once the learner has the frame.
    pub fn push_parts(&mut self, parts: &[&[u8]], owner: Owner) -> Result<Bytes> {
        let len: usize = parts.iter().map(|p| p.len()).sum();
        let Some(slot) = self.free.pop() else {
            return Err(BridgeError::Io(format!("the spool {} is full", self.path.display())));
        };
        if len as u64 > self.slot_len {
            self.free.push(slot);
            return Err(BridgeError::Io(format!("a frame of {len} bytes does not fit the spool's slots")));
        }
        let at = self.offset(slot) as usize;
        let mut to = at + SLOT_HEADER as usize;
        for part in parts {
            self.write(to, part);
            to += part.len();
        }
        // The frame before its slot header: a process killed in between leaves an empty slot.
        fence(Ordering::Release);
        let mut h = [0u8; SLOT_HEADER as usize];
        h[..8].copy_from_slice(&self.next_order.to_le_bytes());
        h[8..].copy_from_slice(&(len as u64).to_le_bytes());
        self.write(at, &h);
        self.next_order += 1;
        self.held.push_back((slot, owner));
        Ok(Bytes::from_owner(SlotBytes { map: Arc::clone(&self.map), at: at + SLOT_HEADER as usize, len }))
    }

    /// Frees the `n` oldest frames (the learner took them, or they will never reach it) and
    /// returns the owners among them.
    pub fn settle(&mut self, n: u64) -> Result<Vec<(u128, u64)>> {
        let mut owners = Vec::new();
        for _ in 0..n {
            let Some((slot, owner)) = self.held.pop_front() else { break };
            self.write(self.offset(slot) as usize, &[0u8; SLOT_HEADER as usize]);
            self.free.push(slot);
            owners.extend(owner);
        }
        Ok(owners)
    }

    /// Removes the spool file.
    pub fn remove(self) -> Result<()> {
        match std::fs::remove_file(&self.path) {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(BridgeError::Io(format!("remove {}: {e}", self.path.display()))),
        }
    }

    fn offset(&self, slot: u64) -> u64 {
        FILE_HEADER + slot * (SLOT_HEADER + self.slot_len)
    }

    /// Copies `bytes` into the file at `at`, which lies inside the mapping (every slot does).
    fn write(&self, at: usize, bytes: &[u8]) {
        assert!(at + bytes.len() <= self.map.len(), "a write past the spool's mapping");
        // SAFETY: the range is inside the mapping (checked above), which is writable and lives as
        // long as `self.map`; `bytes` is no part of the mapping (it comes from the bus or from the
        // caller). What is written is a free slot, whose earlier frame the link has sent (it was
        // settled: the learner had it), or a slot header, which no `SlotBytes` covers.
        unsafe { std::ptr::copy_nonoverlapping(bytes.as_ptr(), self.map.as_mut_ptr().add(at), bytes.len()) }
    }
}

/// A held frame's bytes, where they lie in the mapped spool.
#[derive(Debug)]
struct SlotBytes {
    map: Arc<MmapRaw>,
    at: usize,
    len: usize,
}

impl AsRef<[u8]> for SlotBytes {
    fn as_ref(&self) -> &[u8] {
        // SAFETY: `at..at + len` is a slot's frame inside the mapping, which `self.map` keeps
        // alive; the spool writes that slot again only after `settle` freed it, which the bridge
        // calls once the learner has the frame, that is, after the link has read it.
        unsafe { std::slice::from_raw_parts(self.map.as_ptr().add(self.at), self.len) }
    }
}

/// The frames of a spool file, oldest first.
fn parse(bytes: &[u8]) -> std::result::Result<Vec<Vec<u8>>, String> {
    let u64_at = |at: usize| -> std::result::Result<u64, String> {
        let b = bytes.get(at..at + 8).ok_or("it is cut short")?;
        Ok(u64::from_le_bytes(b.try_into().expect("8 bytes")))
    };
    if bytes.len() < FILE_HEADER as usize || bytes[..4] != MAGIC {
        return Err("no spool header".into());
    }
    let version = u32::from_le_bytes(bytes[4..8].try_into().expect("4 bytes"));
    if version != VERSION {
        return Err(format!("spool version {version}, this bridge's is {VERSION}"));
    }
    let (slot_len, slots) = (u64_at(8)?, u64_at(16)?);
    let stride = SLOT_HEADER.checked_add(slot_len).ok_or("slot length out of range")?;
    let want = slots.checked_mul(stride).and_then(|b| b.checked_add(FILE_HEADER)).ok_or("size out of range")?;
    if bytes.len() as u64 != want {
        return Err(format!("{} bytes where its header says {want}", bytes.len()));
    }
    let mut frames = Vec::new();
    for s in 0..slots {
        let at = (FILE_HEADER + s * stride) as usize;
        let (order, len) = (u64_at(at)?, u64_at(at + 8)?);
        if order == 0 {
            continue;
        }
        if len > slot_len {
            return Err(format!("slot {s} says {len} bytes in a slot of {slot_len}"));
        }
        let start = at + SLOT_HEADER as usize;
        frames.push((order, bytes[start..start + len as usize].to_vec()));
    }
    frames.sort_by_key(|(order, _)| *order);
    Ok(frames.into_iter().map(|(_, f)| f).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("sitecrew-spool-{name}-{}", std::process::id()))
    }

    #[test]
    fn what_a_killed_bridge_left_comes_back_oldest_first_and_settled_frames_do_not() {
        let path = temp("left");
        let (mut s, left) = Spool::open(&path, 8, 3).unwrap();
        assert!(left.is_empty());
        for (seq, f) in [b"one".as_slice(), b"two", b"three"].into_iter().enumerate() {
            assert_eq!(s.push(f, Some((7, seq as u64))).unwrap(), f, "the frame as it lies in its slot");
        }
        assert!(s.push(b"four", None).is_err(), "three slots");
        assert_eq!(s.settle(1).unwrap(), vec![(7, 0)], "the owner of the oldest");
        s.push(b"four", Some((7, 3))).unwrap();
        // The process dies here: nothing is flushed or closed on purpose.
        std::mem::forget(s);
        let (mut s, left) = Spool::open(&path, 8, 3).unwrap();
        assert_eq!(left, vec![b"two".to_vec(), b"three".to_vec(), b"four".to_vec()]);
        assert_eq!(s.len(), 3, "they stay held until settled");
        assert!(s.settle(3).unwrap().is_empty(), "a predecessor's frames have no owner here");
        drop(s);
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn a_grown_spool_keeps_what_it_held_and_takes_more() {
        let path = temp("grow");
        let (mut s, _) = Spool::open(&path, 8, 2).unwrap();
        s.push(b"one", None).unwrap();
        s.push(b"two", None).unwrap();
        assert!(s.push(b"three", None).is_err(), "two slots");
        s.grow(4).unwrap();
        assert_eq!(s.capacity(), 4);
        s.push(b"three", None).unwrap();
        s.push(b"four", None).unwrap();
        s.grow(3).unwrap();
        assert_eq!(s.capacity(), 4, "it never shrinks");
        std::mem::forget(s);
        let (s, left) = Spool::open(&path, 8, 2).unwrap();
        assert_eq!(left, vec![b"one".to_vec(), b"two".to_vec(), b"three".to_vec(), b"four".to_vec()]);
        assert_eq!(s.capacity(), 4);
        drop(s);
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn a_slot_whose_header_was_never_written_is_empty_and_a_spoiled_file_starts_anew() {
        let path = temp("torn");
        let (mut s, _) = Spool::open(&path, 4, 2).unwrap();
        assert_eq!(s.push_parts(&[b"a", b"", b"b"], None).unwrap(), b"ab".as_slice());
        // A frame written without its slot header (killed between the two writes).
        s.file.write_all_at(b"zz", s.offset(1) + SLOT_HEADER).unwrap();
        drop(s);
        let (_, left) = Spool::open(&path, 4, 2).unwrap();
        assert_eq!(left, vec![b"ab".to_vec()]);
        std::fs::write(&path, b"not a spool").unwrap();
        let (s, left) = Spool::open(&path, 4, 2).unwrap();
        assert!(left.is_empty() && s.is_empty());
        assert_eq!(parse(&std::fs::read(&path).unwrap()).unwrap(), Vec::<Vec<u8>>::new());
        std::fs::remove_file(&path).unwrap();
    }
}
