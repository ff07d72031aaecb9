//! Text from files made safe for a terminal.
//!
//! Strings read from a user's file (a blob's provenance, a DBC's names, a log's fields, a
//! plan's values) may hold ESC, newlines or other control characters. Printed raw, an ESC
//! sequence can rewrite the terminal and a newline can forge a line of output (an error
//! that should be one line becomes two). Every such string is printed through [`escaped`]:
//! control characters become Rust-style escapes (`\u{1b}`, `\n`), everything else stays.

use std::borrow::Cow;

/// `s` with every control character (C0, DEL, C1; `char::is_control`) escaped as Rust's
/// `char::escape_debug` writes it; `s` itself when it has none.
pub fn escaped(s: &str) -> Cow<'_, str> {
    if !s.chars().any(char::is_control) {
        return Cow::Borrowed(s);
    }
    let mut out = String::with_capacity(s.len() + 8);
    for c in s.chars() {
        if c.is_control() {
            out.extend(c.escape_debug());
        } else {
            out.push(c);
        }
    }
    Cow::Owned(out)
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
    }
}
