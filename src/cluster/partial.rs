//! Partial images: one rank's fixed-point film, for batch schedulers without MPI
//! (`fvtool render --part r/R` writes one, `fvtool composite` sums them).
//!
//! Layout (little-endian): magic `FVPART01` (8 bytes); width, height, rank, ranks (u32 each);
//! the job key (u64: a hash of the file and of every setting that shapes the image, so that
//! partials of different jobs are never summed); `3 * width * height` u64 counts, row-major
//! from the top-left; the xxh3-64 of all preceding bytes (u64).

use crate::cluster::partition::Part;
use crate::film::Film;
use crate::store::write_atomic;
use std::path::{Path, PathBuf};

const MAGIC: &[u8; 8] = b"FVPART01";
const HEADER_LEN: usize = 32;

/// One rank's share of an image.
#[derive(Clone, Debug)]
pub struct Partial {
    /// Which rank of how many.
    pub part: Part,
    /// A key of the job (file and view): partials of different jobs are refused.
    pub job: u64,
    /// The rank's fixed-point image.
    pub film: Film,
}

/// Why partial images could not be read, written or summed.
#[derive(Debug, thiserror::Error)]
#[allow(missing_docs, reason = "a variant\'s fields are what its message names")]
pub enum PartialError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    /// Not a partial image.
    #[error("{path}: not a FreeVoxel partial image (no FVPART01 magic)")]
    Magic { path: PathBuf },
    /// A partial image that contradicts itself.
    #[error("{path}: {what}")]
    Corrupt { path: PathBuf, what: String },
    /// Nothing to sum.
    #[error("no partial images given")]
    NoParts,
    /// Partials of different jobs.
    #[error("{path}: {what} differs from {first}'s ({mine} against {theirs}): partials of different jobs")]
    Mismatch { path: PathBuf, first: PathBuf, what: &'static str, mine: String, theirs: String },
    /// One rank twice.
    #[error("{path}: rank {rank} of {ranks} again (first in {other})")]
    Duplicate { path: PathBuf, other: PathBuf, rank: u32, ranks: u32 },
    /// Ranks without their partial.
    #[error("rank(s) {missing:?} of {ranks} missing: every rank's partial is needed")]
    Missing { missing: Vec<u32>, ranks: u32 },
}

impl Partial {
    /// The partial's bytes: magic, image size, rank and ranks, the job key, the film's counts
    /// (little-endian), and an xxh3 of all that.
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(HEADER_LEN + 8 * self.film.counts.len() + 8);
        out.extend_from_slice(MAGIC);
        for v in [self.film.width as u32, self.film.height as u32, self.part.rank, self.part.ranks] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&self.job.to_le_bytes());
        for c in &self.film.counts {
            out.extend_from_slice(&c.to_le_bytes());
        }
        let sum = xxhash_rust::xxh3::xxh3_64(&out);
        out.extend_from_slice(&sum.to_le_bytes());
        out
    }

    /// Decodes and validates (sizes, rank range, checksum) before allocating the film.
    pub fn decode(path: &Path, bytes: &[u8]) -> Result<Partial, PartialError> {
        let corrupt = |what: String| PartialError::Corrupt { path: path.to_path_buf(), what };
        if bytes.len() < 8 || &bytes[..8] != MAGIC {
            return Err(PartialError::Magic { path: path.to_path_buf() });
        }
        if bytes.len() < HEADER_LEN + 8 {
            return Err(corrupt(format!("truncated: {} bytes, a header alone is {}", bytes.len(), HEADER_LEN + 8)));
        }
        let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().unwrap());
        let (width, height, rank, ranks) = (u32_at(8), u32_at(12), u32_at(16), u32_at(20));
        let job = u64::from_le_bytes(bytes[24..32].try_into().unwrap());
        let expected = (width as u64)
            .checked_mul(height as u64)
            .and_then(|p| p.checked_mul(24))
            .and_then(|n| n.checked_add((HEADER_LEN + 8) as u64))
            .ok_or_else(|| corrupt(format!("impossible image size {width}x{height}")))?;
        if bytes.len() as u64 != expected {
            return Err(corrupt(format!("{} bytes, but a {width}x{height} partial has {expected} (truncated or padded)", bytes.len())));
        }
        let part = Part::new(rank, ranks).map_err(|e| corrupt(e.to_string()))?;
        let body = &bytes[..bytes.len() - 8];
        let stored = u64::from_le_bytes(bytes[bytes.len() - 8..].try_into().unwrap());
        if xxhash_rust::xxh3::xxh3_64(body) != stored {
            return Err(corrupt("checksum mismatch: the file is damaged".into()));
        }
        let counts = body[HEADER_LEN..].chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().unwrap())).collect();
        Ok(Partial { part, job, film: Film { width: width as usize, height: height as usize, counts } })
    }

    /// Writes the partial to `path`, atomically.
    pub fn write(&self, path: &Path) -> Result<(), PartialError> {
        write_atomic(path, &self.encode()).map_err(|source| PartialError::Io { path: path.to_path_buf(), source })
    }

    /// Reads and checks a partial image.
    pub fn read(path: &Path) -> Result<Partial, PartialError> {
        let bytes = std::fs::read(path).map_err(|source| PartialError::Io { path: path.to_path_buf(), source })?;
        Partial::decode(path, &bytes)
    }
}

/// Sums the partials of one job: every rank exactly once, one image size, one job key.
pub fn composite(parts: &[(PathBuf, Partial)]) -> Result<Film, PartialError> {
    let Some((first_path, first)) = parts.first() else { return Err(PartialError::NoParts) };
    let ranks = first.part.ranks;
    let mut seen: Vec<Option<&Path>> = vec![None; ranks as usize];
    for (path, p) in parts {
        let mismatch = |what, mine: String, theirs: String| PartialError::Mismatch { path: path.clone(), first: first_path.clone(), what, mine, theirs };
        if p.part.ranks != ranks {
            return Err(mismatch("the rank count", p.part.ranks.to_string(), ranks.to_string()));
        }
        if (p.film.width, p.film.height) != (first.film.width, first.film.height) {
            return Err(mismatch("the image size", format!("{}x{}", p.film.width, p.film.height), format!("{}x{}", first.film.width, first.film.height)));
        }
        if p.job != first.job {
            return Err(mismatch("the job key", format!("{:016x}", p.job), format!("{:016x}", first.job)));
        }
        let slot = &mut seen[p.part.rank as usize];
        if let Some(other) = slot {
            return Err(PartialError::Duplicate { path: path.clone(), other: other.to_path_buf(), rank: p.part.rank, ranks });
        }
        *slot = Some(path);
    }
    let missing: Vec<u32> = (0..ranks).filter(|&r| seen[r as usize].is_none()).collect();
    if !missing.is_empty() {
        return Err(PartialError::Missing { missing, ranks });
    }
    let mut film = Film::new(first.film.width, first.film.height);
    for (_, p) in parts {
        film.merge(&p.film);
    }
    Ok(film)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn partial(rank: u32, ranks: u32, job: u64) -> Partial {
        let mut film = Film::new(3, 2);
        for (i, c) in film.counts.iter_mut().enumerate() {
            *c = (i as u64 + 1) << rank;
        }
        Partial { part: Part { rank, ranks }, job, film }
    }

    #[test]
    fn round_trip_and_every_damage_is_named() {
        let p = partial(1, 3, 0xabcdef);
        let bytes = p.encode();
        let q = Partial::decode(Path::new("p"), &bytes).unwrap();
        assert_eq!((q.part, q.job, q.film.counts.clone()), (p.part, p.job, p.film.counts.clone()));
        for cut in [0, 7, 8, 39, bytes.len() - 1] {
            assert!(Partial::decode(Path::new("p"), &bytes[..cut]).is_err(), "cut at {cut}");
        }
        for i in 0..bytes.len() {
            let mut b = bytes.clone();
            b[i] ^= 0x10;
            assert!(Partial::decode(Path::new("p"), &b).is_err(), "flip at byte {i}");
        }
    }

    #[test]
    fn composite_needs_each_rank_once_of_one_job() {
        let parts = |v: Vec<Partial>| v.into_iter().enumerate().map(|(i, p)| (PathBuf::from(format!("p{i}")), p)).collect::<Vec<_>>();
        let film = composite(&parts(vec![partial(2, 3, 7), partial(0, 3, 7), partial(1, 3, 7)])).unwrap();
        assert_eq!(film.counts[0], 1 + 2 + 4);
        let e = composite(&parts(vec![partial(0, 3, 7), partial(2, 3, 7)])).unwrap_err().to_string();
        assert!(e.contains("[1]"), "{e}");
        let e = composite(&parts(vec![partial(0, 2, 7), partial(0, 2, 7)])).unwrap_err().to_string();
        assert!(e.contains("again"), "{e}");
        let e = composite(&parts(vec![partial(0, 2, 7), partial(1, 2, 8)])).unwrap_err().to_string();
        assert!(e.contains("job key"), "{e}");
        let e = composite(&parts(vec![partial(0, 2, 7), partial(1, 3, 7)])).unwrap_err().to_string();
        assert!(e.contains("rank count"), "{e}");
        assert!(matches!(composite(&[]), Err(PartialError::NoParts)));
    }
}
