//! Text from files made safe for a terminal.
//!
//! Strings read from a user's file (a blob's provenance, a DBC's names, a log's fields, a
//! plan's values) may hold ESC, newlines or other control characters. Printed raw, an ESC
//! sequence can rewrite the terminal and a newline can forge a line of output (an error
//! that should be one line becomes two); a bidirectional override (U+202E) reverses what
//! follows it on screen, so a name can read as another. Every such string is printed through
//! [`escaped`]: control characters and the invisible formatting ones (bidi controls,
//! zero-width spaces and joiners, the byte-order mark) become Rust-style escapes
//! (`\u{1b}`, `\n`, `\u{202e}`), everything else stays.

use std::borrow::Cow;

/// Whether `c` is printed escaped: a control character (C0, DEL, C1; `char::is_control`) or
/// an invisible formatting one (Arabic letter mark, zero-width space to right-to-left mark,
/// the bidi embeddings and overrides, the word joiner to invisible plus, the bidi isolates,
/// the byte-order mark).
fn unsafe_char(c: char) -> bool {
    c.is_control()
        || matches!(c, '\u{061c}' | '\u{200b}'..='\u{200f}' | '\u{202a}'..='\u{202e}')
        || matches!(c, '\u{2060}'..='\u{2064}' | '\u{2066}'..='\u{2069}' | '\u{feff}')
}

/// `s` with every [unsafe](unsafe_char) character escaped (`\n`, `\u{1b}`, `\u{202e}`);
/// `s` itself when it has none.
pub fn escaped(s: &str) -> Cow<'_, str> {
    if !s.chars().any(unsafe_char) {
        return Cow::Borrowed(s);
    }
    let mut out = String::with_capacity(s.len() + 8);
    for c in s.chars() {
        if c.is_control() {
            out.extend(c.escape_debug());
        } else if unsafe_char(c) {
            out.push_str(&format!("\\u{{{:x}}}", c as u32));
        } else {
            out.push(c);
        }
    }
    Cow::Owned(out)
}

/// A path as [`escaped`] text (for "wrote PATH" lines and labels).
pub fn path(p: &std::path::Path) -> String {
    escaped(&p.display().to_string()).into_owned()
}

#[cfg(test)]
mod tests {
    use super::escaped;

    #[test]
    fn control_characters_are_escaped_and_the_rest_kept() {
        assert_eq!(escaped("half-cheetah"), "half-cheetah");
        assert_eq!(escaped("da\x1b[2Jx"), "da\\u{1b}[2Jx");
        assert_eq!(escaped("a\nb\rc\td"), "a\\nb\\rc\\td");
        assert_eq!(escaped("\u{7f}\u{9b}é"), "\\u{7f}\\u{9b}é");
        assert!(!escaped("x\ny\u{1b}").contains(char::is_control));
        // Bidi overrides and zero-width characters: visible as escapes.
        assert_eq!(escaped("run\u{202e}bolb.ledom"), "run\\u{202e}bolb.ledom");
        assert_eq!(escaped("a\u{200b}b\u{feff}\u{2066}"), "a\\u{200b}b\\u{feff}\\u{2066}");
        assert_eq!(escaped("日本語 ünïcode"), "日本語 ünïcode");
    }
}
