//! Append-only segment files for the bulky values: frame descriptors and raw frames.
//!
//! sled 0.34 keeps every value it has written or read resident in its page cache, whatever its
//! cache capacity says (`loadtest/sled_resident.rs` measures it), so at 100,000 places the
//! descriptors alone would hold 18 GB of RAM. The bulky values therefore live here, in files
//! that are read with positioned reads (`pread`) and left to the kernel's page cache, which gives
//! the memory back under pressure; sled keeps only a fixed-size [`Location`] per value.
//!
//! # Durability
//! A value is appended and the segment is `fdatasync`ed before the caller commits its location
//! to sled, so a committed location never points at bytes that a crash can lose. A crash between
//! the two leaves unreferenced bytes at the end of a segment: wasted space, never a wrong answer.
//! A torn tail from a crash in the middle of an append is the same (nothing references it); the
//! next append starts after it. Every location carries the CRC-32 of its bytes, checked on read,
//! so corruption is reported instead of returned.
//!
//! # Layout
//! `segments/NNNNNNNN.seg` beside sled's files, numbered from 0; a new segment starts once the
//! current one exceeds [`SEGMENT_BYTES`]. A segment is a plain concatenation of values; it has no
//! header, since the locations in sled are the only index. Bytes of deleted values stay until a
//! compaction (`Store::compact_segments`) copies a mostly dead segment's live values to the tail
//! and retires it: truncated to zero bytes, its name kept so that the numbering has no gaps.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};

use super::StoreError;

/// A segment grows to about this size before the next one starts (a value never spans two).
pub const SEGMENT_BYTES: u64 = 1 << 30;

/// Where one value lives: segment number, byte offset, length and the CRC-32 of the bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Location {
    pub segment: u32,
    pub offset: u64,
    pub len: u32,
    pub crc: u32,
}

/// Encoded size of a [`Location`].
pub const LOCATION_BYTES: usize = 20;

impl Location {
    /// Big-endian segment, offset, length, CRC.
    pub fn to_bytes(self) -> [u8; LOCATION_BYTES] {
        let mut out = [0u8; LOCATION_BYTES];
        out[0..4].copy_from_slice(&self.segment.to_be_bytes());
        out[4..12].copy_from_slice(&self.offset.to_be_bytes());
        out[12..16].copy_from_slice(&self.len.to_be_bytes());
        out[16..20].copy_from_slice(&self.crc.to_be_bytes());
        out
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self, StoreError> {
        let raw: &[u8; LOCATION_BYTES] = bytes.try_into().map_err(|_| {
            StoreError::Corrupt(format!(
                "a segment location is {} bytes, not {LOCATION_BYTES}",
                bytes.len()
            ))
        })?;
        let word = |at: usize| u32::from_be_bytes([raw[at], raw[at + 1], raw[at + 2], raw[at + 3]]);
        let mut offset = [0u8; 8];
        offset.copy_from_slice(&raw[4..12]);
        Ok(Self {
            segment: word(0),
            offset: u64::from_be_bytes(offset),
            len: word(12),
            crc: word(16),
        })
    }
}

struct Tail {
    segment: u32,
    len: u64,
}

/// The segment files of one database directory. Cheap to share; appends serialise on a mutex,
/// reads do not wait for them.
pub struct SegmentLog {
    dir: PathBuf,
    segment_bytes: u64,
    /// Open files by segment number (every segment so far; the last is the one appended to).
    files: RwLock<Vec<Arc<File>>>,
    tail: Mutex<Tail>,
}

fn io_error(what: &str, path: &Path, e: std::io::Error) -> StoreError {
    StoreError::Io(format!("{what} {}: {e}", path.display()))
}

fn segment_path(dir: &Path, segment: u32) -> PathBuf {
    dir.join(format!("{segment:08}.seg"))
}

fn open_segment(path: &Path) -> Result<File, StoreError> {
    OpenOptions::new()
        .read(true)
        .append(true)
        .create(true)
        .open(path)
        .map_err(|e| io_error("opening segment", path, e))
}

impl SegmentLog {
    /// Opens (creating if needed) the segments in `dir`. Segments are numbered without gaps; a
    /// gap means a file was lost, which is refused rather than papered over.
    pub fn open(dir: &Path) -> Result<Self, StoreError> {
        Self::open_with_segment_bytes(dir, SEGMENT_BYTES)
    }

    /// [`SegmentLog::open`] with segments of about `segment_bytes` (tests use small ones).
    pub fn open_with_segment_bytes(dir: &Path, segment_bytes: u64) -> Result<Self, StoreError> {
        std::fs::create_dir_all(dir).map_err(|e| io_error("creating", dir, e))?;
        let mut numbers = Vec::new();
        let entries = std::fs::read_dir(dir).map_err(|e| io_error("listing", dir, e))?;
        for entry in entries {
            let entry = entry.map_err(|e| io_error("listing", dir, e))?;
            let name = entry.file_name();
            let Some(stem) = name.to_str().and_then(|n| n.strip_suffix(".seg")) else {
                continue;
            };
            let number = stem.parse::<u32>().map_err(|_| {
                StoreError::Corrupt(format!("unexpected segment file name {stem}.seg"))
            })?;
            numbers.push(number);
        }
        numbers.sort_unstable();
        if numbers
            .iter()
            .zip(0u32..)
            .any(|(&n, expected)| n != expected)
        {
            return Err(StoreError::Corrupt(format!(
                "segment files in {} are not numbered 0..{}: {numbers:?}",
                dir.display(),
                numbers.len()
            )));
        }
        let count = u32::try_from(numbers.len().max(1))
            .map_err(|_| StoreError::Corrupt("too many segment files".into()))?;
        let mut files = Vec::new();
        for segment in 0..count {
            files.push(Arc::new(open_segment(&segment_path(dir, segment))?));
        }
        let last = count - 1;
        let len = Self::length_of(&files[last as usize], &segment_path(dir, last))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            segment_bytes: segment_bytes.max(1),
            files: RwLock::new(files),
            tail: Mutex::new(Tail { segment: last, len }),
        })
    }

    fn length_of(file: &File, path: &Path) -> Result<u64, StoreError> {
        Ok(file
            .metadata()
            .map_err(|e| io_error("reading the length of", path, e))?
            .len())
    }

    fn file(&self, segment: u32) -> Result<Arc<File>, StoreError> {
        let files = self.files.read().map_err(|_| StoreError::Poisoned)?;
        files.get(segment as usize).cloned().ok_or_else(|| {
            StoreError::Corrupt(format!(
                "a location names segment {segment}, but only {} exist",
                files.len()
            ))
        })
    }

    /// Appends `values` and makes them durable; returns their locations in order. Returns only
    /// after `fdatasync`, so the caller may commit the locations at once.
    pub fn append(&self, values: &[&[u8]]) -> Result<Vec<Location>, StoreError> {
        let mut locations = Vec::with_capacity(values.len());
        // Files that received bytes, synced after the lock is released so that concurrent
        // uploads share the wait for the disk.
        let mut written: Vec<Arc<File>> = Vec::new();
        {
            let mut tail = self.tail.lock().map_err(|_| StoreError::Poisoned)?;
            for value in values {
                let len = u32::try_from(value.len()).map_err(|_| {
                    StoreError::Invalid(format!("a value of {} bytes is too long", value.len()))
                })?;
                if tail.len > 0 && tail.len + u64::from(len) > self.segment_bytes {
                    self.start_segment(&mut tail)?;
                }
                let file = self.file(tail.segment)?;
                let path = segment_path(&self.dir, tail.segment);
                if let Err(e) = (&*file).write_all(value) {
                    // Part of the value may have landed; appending resumes after whatever did.
                    tail.len = Self::length_of(&file, &path)?;
                    return Err(io_error("appending to", &path, e));
                }
                locations.push(Location {
                    segment: tail.segment,
                    offset: tail.len,
                    len,
                    crc: crc32fast::hash(value),
                });
                tail.len += u64::from(len);
                if !written.iter().any(|f| Arc::ptr_eq(f, &file)) {
                    written.push(file);
                }
            }
        }
        for file in written {
            file.sync_data()
                .map_err(|e| io_error("syncing a segment in", &self.dir, e))?;
        }
        Ok(locations)
    }

    /// Appends `values` (a tag and its bytes) in batches of about `batch_bytes`. Once a batch is
    /// durable, `commit` gets its tags with their new locations, so a caller can record them
    /// batch by batch while holding only one batch of bytes. Returns the bytes appended.
    pub fn append_in_batches<T, B: AsRef<[u8]>>(
        &self,
        values: impl IntoIterator<Item = Result<(T, B), StoreError>>,
        batch_bytes: usize,
        mut commit: impl FnMut(Vec<(T, Location)>) -> Result<(), StoreError>,
    ) -> Result<u64, StoreError> {
        let mut appended = 0u64;
        let mut write = |batch: Vec<(T, B)>| -> Result<(), StoreError> {
            if batch.is_empty() {
                return Ok(());
            }
            let locations = {
                let bytes: Vec<&[u8]> = batch.iter().map(|(_, b)| b.as_ref()).collect();
                self.append(&bytes)?
            };
            appended += locations.iter().map(|l| u64::from(l.len)).sum::<u64>();
            commit(
                batch
                    .into_iter()
                    .map(|(tag, _)| tag)
                    .zip(locations)
                    .collect(),
            )
        };
        let mut pending = Vec::new();
        let mut pending_bytes = 0usize;
        for value in values {
            let (tag, bytes) = value?;
            pending_bytes += bytes.as_ref().len();
            pending.push((tag, bytes));
            if pending_bytes >= batch_bytes {
                write(std::mem::take(&mut pending))?;
                pending_bytes = 0;
            }
        }
        write(pending)?;
        Ok(appended)
    }

    fn start_segment(&self, tail: &mut Tail) -> Result<(), StoreError> {
        let next = tail
            .segment
            .checked_add(1)
            .ok_or_else(|| StoreError::Corrupt("segment numbers exhausted".into()))?;
        let file = Arc::new(open_segment(&segment_path(&self.dir, next))?);
        // The new file's directory entry must survive a crash before anything points into it.
        File::open(&self.dir)
            .and_then(|d| d.sync_all())
            .map_err(|e| io_error("syncing", &self.dir, e))?;
        self.files
            .write()
            .map_err(|_| StoreError::Poisoned)?
            .push(file);
        *tail = Tail {
            segment: next,
            len: 0,
        };
        Ok(())
    }

    /// The bytes at `location`, checked against its CRC.
    pub fn read(&self, location: Location) -> Result<Vec<u8>, StoreError> {
        let file = self.file(location.segment)?;
        let mut bytes = vec![0u8; location.len as usize];
        file.read_exact_at(&mut bytes, location.offset)
            .map_err(|e| {
                io_error(
                    &format!("reading {} bytes at {} of", location.len, location.offset),
                    &segment_path(&self.dir, location.segment),
                    e,
                )
            })?;
        if crc32fast::hash(&bytes) != location.crc {
            return Err(StoreError::Corrupt(format!(
                "segment {} bytes {}..+{} fail their checksum",
                location.segment, location.offset, location.len
            )));
        }
        Ok(bytes)
    }

    /// The segment appended to now (never retired).
    pub fn tail_segment(&self) -> Result<u32, StoreError> {
        Ok(self.tail.lock().map_err(|_| StoreError::Poisoned)?.segment)
    }

    /// The size of every segment file, by number.
    pub fn segment_lengths(&self) -> Result<Vec<u64>, StoreError> {
        let files = self.files.read().map_err(|_| StoreError::Poisoned)?;
        (0u32..)
            .zip(files.iter())
            .map(|(segment, file)| Self::length_of(file, &segment_path(&self.dir, segment)))
            .collect()
    }

    /// Frees a segment that nothing points into any more: truncated to zero bytes and synced. The
    /// file stays (empty) so that the numbering has no gaps. The tail is never retired.
    pub fn retire(&self, segment: u32) -> Result<u64, StoreError> {
        if segment >= self.tail_segment()? {
            return Err(StoreError::Invalid(format!(
                "segment {segment} is the one appended to; it cannot be retired"
            )));
        }
        let file = self.file(segment)?;
        let path = segment_path(&self.dir, segment);
        let freed = Self::length_of(&file, &path)?;
        file.set_len(0)
            .and_then(|()| file.sync_all())
            .map_err(|e| io_error("truncating", &path, e))?;
        Ok(freed)
    }

    /// Total size of the segment files.
    pub fn bytes_on_disk(&self) -> Result<u64, StoreError> {
        let files = self.files.read().map_err(|_| StoreError::Poisoned)?;
        let mut total = 0;
        for (segment, file) in (0u32..).zip(files.iter()) {
            total += Self::length_of(file, &segment_path(&self.dir, segment))?;
        }
        Ok(total)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp() -> Result<tempfile::TempDir, StoreError> {
        tempfile::tempdir().map_err(|e| StoreError::Io(e.to_string()))
    }

    #[test]
    fn values_read_back_after_reopening() -> Result<(), StoreError> {
        let dir = temp()?;
        let values: Vec<Vec<u8>> = (0..20u8).map(|i| vec![i; 100 + usize::from(i)]).collect();
        let slices: Vec<&[u8]> = values.iter().map(Vec::as_slice).collect();
        let locations = SegmentLog::open(dir.path())?.append(&slices)?;
        let log = SegmentLog::open(dir.path())?;
        for (value, location) in values.iter().zip(&locations) {
            assert_eq!(&log.read(*location)?, value);
            assert_eq!(Location::from_bytes(&location.to_bytes())?, *location);
        }
        // Appends after reopening go after the old values.
        let more = log.append(&[b"after".as_slice()])?;
        assert_eq!(
            more[0].offset,
            locations.iter().map(|l| u64::from(l.len)).sum::<u64>()
        );
        assert_eq!(log.read(more[0])?, b"after");
        Ok(())
    }

    #[test]
    fn a_torn_tail_is_skipped_and_a_flipped_byte_is_reported() -> Result<(), StoreError> {
        let dir = temp()?;
        let first = SegmentLog::open(dir.path())?.append(&[b"kept value".as_slice()])?[0];
        // A crash in the middle of the next append: bytes nothing references.
        let path = segment_path(dir.path(), 0);
        let mut file = OpenOptions::new()
            .append(true)
            .open(&path)
            .map_err(|e| StoreError::Io(e.to_string()))?;
        file.write_all(b"torn")
            .map_err(|e| StoreError::Io(e.to_string()))?;
        drop(file);
        let log = SegmentLog::open(dir.path())?;
        let next = log.append(&[b"next".as_slice()])?[0];
        assert_eq!(next.offset, first.len as u64 + 4);
        assert_eq!(log.read(first)?, b"kept value");
        assert_eq!(log.read(next)?, b"next");
        // A value whose bytes changed on disk fails its checksum instead of being returned.
        let file = OpenOptions::new()
            .write(true)
            .open(&path)
            .map_err(|e| StoreError::Io(e.to_string()))?;
        file.write_all_at(b"K", 0)
            .map_err(|e| StoreError::Io(e.to_string()))?;
        assert!(matches!(log.read(first), Err(StoreError::Corrupt(_))));
        // A location past the end or in a missing segment is an error, not a panic.
        let past = Location {
            offset: 1 << 20,
            ..next
        };
        assert!(matches!(log.read(past), Err(StoreError::Io(_))));
        let missing = Location { segment: 9, ..next };
        assert!(matches!(log.read(missing), Err(StoreError::Corrupt(_))));
        Ok(())
    }

    #[test]
    fn batched_appends_commit_each_batch_once_its_bytes_are_durable() -> Result<(), StoreError> {
        let dir = temp()?;
        let log = SegmentLog::open(dir.path())?;
        let values: Vec<(usize, Vec<u8>)> = (0..10).map(|i| (i, vec![i as u8; 100])).collect();
        let mut batches = Vec::new();
        let appended = log.append_in_batches(
            values.iter().map(|(i, v)| Ok((*i, v.as_slice()))),
            250,
            |located| {
                for (i, location) in &located {
                    // Readable by the time the batch is handed over.
                    assert_eq!(log.read(*location)?, values[*i].1);
                }
                batches.push(located.iter().map(|(i, _)| *i).collect::<Vec<_>>());
                Ok(())
            },
        )?;
        assert_eq!(appended, 1000);
        assert_eq!(
            batches,
            vec![vec![0, 1, 2], vec![3, 4, 5], vec![6, 7, 8], vec![9]]
        );
        // An error from the values stops the appends and is returned.
        let failing = [Ok((0, b"a".as_slice())), Err(StoreError::Poisoned)];
        assert!(matches!(
            log.append_in_batches(failing, 250, |_| Ok(())),
            Err(StoreError::Poisoned)
        ));
        Ok(())
    }

    #[test]
    fn a_missing_segment_file_is_refused() -> Result<(), StoreError> {
        let dir = temp()?;
        SegmentLog::open(dir.path())?;
        std::fs::rename(segment_path(dir.path(), 0), segment_path(dir.path(), 1))
            .map_err(|e| StoreError::Io(e.to_string()))?;
        assert!(matches!(
            SegmentLog::open(dir.path()),
            Err(StoreError::Corrupt(_))
        ));
        Ok(())
    }

    #[test]
    fn a_full_segment_rolls_over_and_a_retired_one_keeps_its_number() -> Result<(), StoreError> {
        let dir = temp()?;
        let log = SegmentLog::open_with_segment_bytes(dir.path(), 3)?;
        let locations = log.append(&[b"ab".as_slice(), b"cd".as_slice()])?;
        assert_eq!((locations[0].segment, locations[0].offset), (0, 0));
        assert_eq!((locations[1].segment, locations[1].offset), (1, 0));
        assert!(matches!(log.retire(1), Err(StoreError::Invalid(_))));
        assert_eq!(log.retire(0)?, 2);
        assert_eq!(log.segment_lengths()?, vec![0, 2]);
        let reopened = SegmentLog::open(dir.path())?;
        assert_eq!(reopened.read(locations[1])?, b"cd");
        assert!(reopened.read(locations[0]).is_err());
        assert_eq!(reopened.append(&[b"e".as_slice()])?[0].offset, 2);
        Ok(())
    }
}
