//! Reading files that come from users or other tools: they are untrusted, so a reader takes
//! regular files only, refuses one over its size limit before reading it, and YAML is checked
//! for nesting depth before a parser spends time on it.

use std::io::{Error, ErrorKind, Read};
use std::path::Path;

/// Size limit of configuration-like files (parameters, missions, calibration): far above any
/// real one (the generated default parameters file is about 10 KB).
pub const CONFIG_MAX_BYTES: u64 = 1 << 20;
/// Size limit of data tables (trajectories, dataset indexes): an hour of 200 Hz ground truth
/// in EuRoC's CSV is about 120 MB.
pub const TABLE_MAX_BYTES: u64 = 256 << 20;
/// Deepest YAML nesting accepted: flow brackets (`[`, `{`) open at once.
pub const YAML_MAX_FLOW_DEPTH: usize = 32;
/// Widest YAML indentation accepted, columns (block nesting).
pub const YAML_MAX_INDENT: usize = 64;

/// The whole text of a regular file of at most `max_bytes` bytes. Errors are `io::Error`s
/// whose message says what was wrong (not a regular file, too large, not UTF-8), for the
/// caller to wrap with the file's role.
pub fn read_text(path: &Path, max_bytes: u64) -> std::io::Result<String> {
    let meta = std::fs::metadata(path)?;
    if !meta.is_file() {
        return Err(Error::new(
            ErrorKind::InvalidInput,
            "not a regular file (a folder, device or pipe)",
        ));
    }
    if meta.len() > max_bytes {
        return Err(too_large(meta.len(), max_bytes));
    }
    let mut text = String::new();
    std::fs::File::open(path)?
        .take(max_bytes + 1)
        .read_to_string(&mut text)?;
    if text.len() as u64 > max_bytes {
        // The file grew while it was read.
        return Err(too_large(text.len() as u64, max_bytes));
    }
    Ok(text)
}

fn too_large(len: u64, max: u64) -> Error {
    Error::new(
        ErrorKind::InvalidData,
        format!("{len} bytes, more than the limit of {max}"),
    )
}

/// Checks YAML text for nesting a parser would spend long on: more than
/// [`YAML_MAX_FLOW_DEPTH`] open flow brackets, or indentation past [`YAML_MAX_INDENT`]
/// columns. Brackets inside quoted scalars and comments do not count. Returns the 1-based
/// line of the first excess and what it is.
pub fn check_yaml_nesting(text: &str) -> Result<(), (usize, String)> {
    let mut depth = 0usize;
    for (n, line) in text.lines().enumerate() {
        let indent = line.len() - line.trim_start_matches(' ').len();
        if indent > YAML_MAX_INDENT && !line.trim().is_empty() {
            return Err((
                n + 1,
                format!("indented {indent} columns, more than {YAML_MAX_INDENT}"),
            ));
        }
        let mut quote: Option<char> = None;
        let mut prev = ' ';
        for c in line.chars() {
            match (quote, c) {
                (Some('"'), '"') if prev != '\\' => quote = None,
                (Some('\''), '\'') => quote = None,
                (Some(_), _) => {}
                (None, '"' | '\'') => quote = Some(c),
                (None, '#') if prev == ' ' || prev == '\t' => break,
                (None, '[' | '{') => {
                    depth += 1;
                    if depth > YAML_MAX_FLOW_DEPTH {
                        return Err((
                            n + 1,
                            format!("more than {YAML_MAX_FLOW_DEPTH} nested brackets"),
                        ));
                    }
                }
                (None, ']' | '}') => depth = depth.saturating_sub(1),
                _ => {}
            }
            prev = c;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_regular_files_within_the_limit_are_read() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let file = dir.path().join("p.yaml");
        std::fs::write(&file, "a: 1\n").expect("write");
        assert_eq!(read_text(&file, 100).expect("small file"), "a: 1\n");
        let e = read_text(&file, 3).expect_err("over the limit");
        assert!(
            e.to_string().contains("5 bytes, more than the limit of 3"),
            "{e}"
        );
        let e = read_text(dir.path(), 100).expect_err("a folder");
        assert!(e.to_string().contains("not a regular file"), "{e}");
        let e = read_text(Path::new("/dev/zero"), 100).expect_err("a device");
        assert!(e.to_string().contains("not a regular file"), "{e}");
    }

    #[test]
    fn deep_yaml_is_refused_and_ordinary_yaml_passes() {
        let ordinary = "a:\n  b: [1, 2, {c: \"[[[[\"}]  # [[[[ in a comment\n  d: '{{{{'\n";
        assert_eq!(check_yaml_nesting(ordinary), Ok(()));
        let deep = format!("a: {}\n", "[".repeat(YAML_MAX_FLOW_DEPTH + 1));
        let (line, what) = check_yaml_nesting(&deep).expect_err("deep flow nesting");
        assert_eq!(line, 1);
        assert!(what.contains("nested brackets"), "{what}");
        let wide = format!("a:\n{}b: 1\n", " ".repeat(YAML_MAX_INDENT + 1));
        assert_eq!(check_yaml_nesting(&wide).map_err(|e| e.0), Err(2));
    }
}
