//! The preamble every blob starts with: its magic, the versions this crate reads and
//! writes, and its fixed length. Its own module because the parser and the refusals both
//! name these, and the refusals must not import the format module that re-exports them.

/// The four bytes every blob starts with.
pub const MAGIC: [u8; 4] = *b"DAFB";
/// The newest format version this crate reads and writes (2: adds the [`Input`](super::Input)
/// kind; 3: adds the [`Training`](super::Training) settings; 4: adds the learner description;
/// 5: int8 weight matrices, each table entry with its [`Encoding`](super::Encoding)).
pub const FORMAT_VERSION: u16 = 5;
/// The oldest format version this crate reads. A blob whose input is plain frames is
/// written as version 1, so firmware built before version 2 still reads it, and refuses
/// (by version) a stacked-input blob it could not run correctly.
pub const MIN_FORMAT_VERSION: u16 = 1;
/// Size of the fixed preamble (magic, version, flags, header length, total length).
pub const PREAMBLE_LEN: usize = 16;
