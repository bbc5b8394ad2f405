//! Output files that are complete after any stop: every file is written
//! under a temporary name beside it and renamed into place when it is
//! finished, so that a file under its own name is always a whole one (never
//! truncated, never a half-overwritten one of an earlier run). A file
//! written in one go uses [`write_atomically`]; a streamed one (hlogs,
//! recordings) a [`PartialFile`], which its writer keeps consistent at every
//! flush (whole hlog intervals, an NPY header that counts the rows written),
//! so that what a SIGKILL leaves under the temporary name is readable too.

use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// The temporary name of `path`: `.NAME.partial` in the same directory
/// (hidden from globs like `*.npy`; the same file system, so the rename is
/// atomic).
pub fn partial_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map_or_else(|| "output".into(), |n| n.to_string_lossy().into_owned());
    path.with_file_name(format!(".{name}.partial"))
}

/// Writes `contents` to `path` through [`partial_path`] and a rename.
pub fn write_atomically(path: &Path, contents: impl AsRef<[u8]>) -> std::io::Result<()> {
    write_atomically_with(path, |w| w.write_all(contents.as_ref()))
}

/// Lets `fill` write the file through a buffer under [`partial_path`], then
/// flushes, syncs and renames it to `path`; on an error the partial file is
/// removed and `path` is left as it was.
pub fn write_atomically_with(
    path: &Path,
    fill: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> std::io::Result<()> {
    let partial = partial_path(path);
    let result = (|| {
        let mut w = BufWriter::new(File::create(&partial)?);
        fill(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        std::fs::rename(&partial, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&partial);
    }
    result
}

/// A streamed output file: written under [`partial_path`] through a buffer,
/// renamed to its own name by [`PartialFile::commit`]. Dropped without a
/// commit, it stays under the temporary name.
#[derive(Debug)]
pub struct PartialFile {
    out: BufWriter<File>,
    partial: PathBuf,
    path: PathBuf,
}

impl PartialFile {
    /// Creates (truncates) `path`'s temporary file; `path` itself is not
    /// touched until the commit.
    pub fn create(path: &Path) -> std::io::Result<Self> {
        Self::with_capacity(8 << 10, path)
    }

    /// [`PartialFile::create`] with a buffer of `capacity` bytes.
    pub fn with_capacity(capacity: usize, path: &Path) -> std::io::Result<Self> {
        let partial = partial_path(path);
        let out = BufWriter::with_capacity(capacity, File::create(&partial)?);
        Ok(Self {
            out,
            partial,
            path: path.to_path_buf(),
        })
    }

    /// The name the file gets at the commit.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The temporary name it has until then.
    pub fn partial(&self) -> &Path {
        &self.partial
    }

    /// Flushes the buffer and overwrites `bytes` at offset `at` (an NPY
    /// header's row count), then returns to the end of the file.
    pub fn overwrite_at(&mut self, at: u64, bytes: &[u8]) -> std::io::Result<()> {
        self.out.flush()?;
        let file = self.out.get_mut();
        file.seek(SeekFrom::Start(at))?;
        file.write_all(bytes)?;
        file.seek(SeekFrom::End(0))?;
        Ok(())
    }

    /// Flushes, syncs and renames the file to its own name.
    pub fn commit(self) -> std::io::Result<()> {
        let file = self.out.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        std::fs::rename(&self.partial, &self.path)
    }
}

impl Write for PartialFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.out.write(buf)
    }

    fn write_all(&mut self, buf: &[u8]) -> std::io::Result<()> {
        self.out.write_all(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_appears_whole_or_not_at_all() {
        let dir = std::env::temp_dir().join(format!("rtfiles{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("table.txt");
        write_atomically(&path, "one\n").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "one\n");
        // a failing writer leaves the old file and no partial one
        let err = write_atomically_with(&path, |w| {
            w.write_all(b"half")?;
            Err(std::io::Error::other("cut"))
        });
        assert!(err.is_err());
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "one\n");
        assert!(!partial_path(&path).exists());
        assert_eq!(
            partial_path(&path).file_name().unwrap(),
            ".table.txt.partial"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_streamed_file_has_its_own_name_only_once_committed() {
        let dir = std::env::temp_dir().join(format!("rtfiles-s{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("log.hlog");
        std::fs::write(&path, "old run\n").unwrap();
        let mut f = PartialFile::create(&path).unwrap();
        f.write_all(b"0000 rows\n").unwrap();
        f.overwrite_at(0, b"0001").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "old run\n");
        assert_eq!(
            std::fs::read_to_string(partial_path(&path)).unwrap(),
            "0001 rows\n"
        );
        f.write_all(b"row\n").unwrap();
        f.commit().unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "0001 rows\nrow\n");
        assert!(!partial_path(&path).exists());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
