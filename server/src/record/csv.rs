//! CSV as the server writes it (a session's frames, a study's answers): each table's columns
//! defined once, as a name and the field's text for a row, and every field quoted where it must
//! be (RFC 4180: a comma, a quote or a line break), so pandas reads it as is.

use std::borrow::Cow;

/// One column of a table of `R` rows: its header name and its field for a row (empty: missing),
/// given what the whole table shares (`C`: the first frame's time, say; nothing by default).
pub struct Column<R, C = ()> {
    /// The header's name.
    pub name: &'static str,
    /// The field's text for a row, before quoting.
    pub field: fn(&R, &C) -> String,
}

/// A field, quoted when it must be.
pub fn quoted(text: &str) -> Cow<'_, str> {
    if text.contains([',', '"', '\n', '\r']) {
        Cow::Owned(format!("\"{}\"", text.replace('"', "\"\"")))
    } else {
        Cow::Borrowed(text)
    }
}

/// The header line's names, comma-separated (no line break).
pub fn header<R, C>(columns: &[Column<R, C>]) -> String {
    columns.iter().map(|c| quoted(c.name)).collect::<Vec<_>>().join(",")
}

/// A row's fields, comma-separated (no line break).
pub fn row<R, C>(columns: &[Column<R, C>], value: &R, shared: &C) -> String {
    columns.iter().map(|c| quoted(&(c.field)(value, shared)).into_owned()).collect::<Vec<_>>().join(",")
}

/// A table: the header, then a line per row, each ending in `\n`.
pub fn table<'a, R: 'a>(columns: &[Column<R>], rows: impl IntoIterator<Item = &'a R>) -> String {
    let mut out = header(columns) + "\n";
    for value in rows {
        out += &row(columns, value, &());
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_with_separators_are_quoted_and_quotes_doubled() {
        let columns: &[Column<(&str, i64)>] = &[
            Column { name: "text", field: |r, _| r.0.to_owned() },
            Column { name: "n", field: |r, _| r.1.to_string() },
        ];
        let text = table(columns, &[("plain", 1), ("a, \"b\"\nc", 2)]);
        assert_eq!(text, "text,n\nplain,1\n\"a, \"\"b\"\"\nc\",2\n");
    }
}
