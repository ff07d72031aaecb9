//! Reading the files a command is given, under two rules shared by firmware-sim and
//! host-train:
//!
//! - **Only regular files are read.** A FIFO with no writer would block `open` forever, a
//!   directory or a device would give an unhelpful error or none; each is refused with its
//!   path and what it is. The file is opened with `O_NONBLOCK` (so a FIFO's `open` returns at
//!   once) and its type is checked on the open descriptor (so nothing can swap it between
//!   the check and the read); for a regular file the flag changes nothing.
//! - **No output replaces an input.** Every file read through this module is remembered by
//!   device and inode, and [`crate::atomic::write_atomic`] refuses to replace one: another
//!   spelling of the path, a symlink or a hard link to an input all name the same inode. The
//!   implicit inputs count too (the map beside a DBC, a run's checkpoint and pointer), as
//!   long as they are read here or [`remember`]ed.
//!
//! A run's own state (its checkpoints, metrics, progress files) is read with `std::fs`,
//! not through here: a resumed run replaces those by design.

use crate::error::SimError;
use std::fs::File;
use std::io::Read;
use std::os::unix::fs::{FileTypeExt, MetadataExt, OpenOptionsExt};
use std::path::Path;
use std::sync::Mutex;

/// (device, inode) of every file read through this module in this process.
static READ: Mutex<Vec<(u64, u64)>> = Mutex::new(Vec::new());

fn kind(t: std::fs::FileType) -> &'static str {
    if t.is_dir() {
        "a directory"
    } else if t.is_fifo() {
        "a FIFO (named pipe)"
    } else if t.is_socket() {
        "a socket"
    } else if t.is_char_device() {
        "a character device"
    } else if t.is_block_device() {
        "a block device"
    } else {
        "not a regular file"
    }
}

fn not_regular(path: &Path, what: &str) -> SimError {
    SimError::Io(
        path.to_path_buf(),
        std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("is {what}, not a regular file; inputs are read from regular files only"),
        ),
    )
}

/// Opens `path` for reading if it is a regular file (see the module docs) and remembers it
/// as an input.
pub fn open(path: &Path) -> Result<File, SimError> {
    let (file, dev, ino) = open_regular(path)?;
    remember_id(dev, ino);
    Ok(file)
}

/// The text of a run's own state file (a checkpoint's pointer or metadata): a regular file
/// only, like an input, but not remembered as one (the run replaces it as it goes).
pub fn read_state_to_string(path: &Path) -> Result<String, SimError> {
    let mut text = String::new();
    open_regular(path)?
        .0
        .read_to_string(&mut text)
        .map_err(|e| SimError::Io(path.to_path_buf(), e))?;
    Ok(text)
}

/// [`read_state_to_string`] as bytes.
pub fn read_state(path: &Path) -> Result<Vec<u8>, SimError> {
    let mut bytes = Vec::new();
    open_regular(path)?
        .0
        .read_to_end(&mut bytes)
        .map_err(|e| SimError::Io(path.to_path_buf(), e))?;
    Ok(bytes)
}

fn open_regular(path: &Path) -> Result<(File, u64, u64), SimError> {
    let io = |e| SimError::Io(path.to_path_buf(), e);
    // What cannot be opened for reading at all (a Unix socket: ENXIO) is named before the
    // open, not left to the OS's error; the check after the open covers a file swapped in
    // between.
    if let Ok(meta) = std::fs::metadata(path)
        && !meta.file_type().is_file()
    {
        return Err(not_regular(path, kind(meta.file_type())));
    }
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)
        .map_err(io)?;
    let meta = file.metadata().map_err(io)?;
    if !meta.file_type().is_file() {
        return Err(not_regular(path, kind(meta.file_type())));
    }
    Ok((file, meta.dev(), meta.ino()))
}

/// The bytes of the regular file `path`, remembered as an input.
pub fn read(path: &Path) -> Result<Vec<u8>, SimError> {
    let mut bytes = Vec::new();
    open(path)?.read_to_end(&mut bytes).map_err(|e| SimError::Io(path.to_path_buf(), e))?;
    Ok(bytes)
}

/// The text of the regular file `path` (UTF-8), remembered as an input.
pub fn read_to_string(path: &Path) -> Result<String, SimError> {
    let mut text = String::new();
    open(path)?.read_to_string(&mut text).map_err(|e| SimError::Io(path.to_path_buf(), e))?;
    Ok(text)
}

/// Remembers `path` as an input without reading it here (a file another reader opens, such
/// as a run's checkpoint when `export` reads it). Nothing if it does not exist.
pub fn remember(path: &Path) {
    if let Ok(m) = std::fs::metadata(path) {
        remember_id(m.dev(), m.ino());
    }
}

fn remember_id(dev: u64, ino: u64) {
    let mut read = READ.lock().unwrap_or_else(|p| p.into_inner());
    if !read.contains(&(dev, ino)) {
        read.push((dev, ino));
    }
}

/// Whether `path` is (another name of) a file this process read as an input.
pub fn is_input(path: &Path) -> bool {
    let Ok(m) = std::fs::metadata(path) else {
        return false; // a new file is no input
    };
    READ.lock().unwrap_or_else(|p| p.into_inner()).contains(&(m.dev(), m.ino()))
}

/// What an output over an input is told.
pub const OVER_AN_INPUT: &str = "is a file this command reads (an input, or the same file under another name or link); a command does not overwrite its own input";

/// Refuses to write `path` when it is (another name of) a file this process read as an
/// input. [`crate::atomic::write_atomic`] calls it first, and [`crate::atomic::rename`] (which
/// every output's last step passes through) refuses the same.
pub fn check_output(path: &Path) -> Result<(), SimError> {
    if is_input(path) {
        return Err(SimError::OutputRefused(format!("{}: {OVER_AN_INPUT}", path.display())));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fifo_is_refused_at_once_and_inputs_are_not_replaced() {
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("pipe");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: mkfifo with a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let e = read(&fifo).unwrap_err().to_string();
        assert!(e.contains("FIFO") && e.contains("pipe"), "{e}");
        let e = read(dir.path()).unwrap_err().to_string();
        assert!(e.contains("a directory"), "{e}");

        let input = dir.path().join("in.txt");
        std::fs::write(&input, "x").unwrap();
        let link = dir.path().join("hard");
        std::fs::hard_link(&input, &link).unwrap();
        assert!(check_output(&link).is_ok(), "not read yet");
        assert_eq!(read_to_string(&input).unwrap(), "x");
        for out in [input.clone(), link, dir.path().join(".").join("in.txt")] {
            assert!(check_output(&out).is_err(), "{}", out.display());
        }
        assert!(check_output(&dir.path().join("new.txt")).is_ok());
    }
}
