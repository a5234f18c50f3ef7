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

/// Writes `bytes` to `path` so that a crash at any moment leaves the old file or the new one,
/// never a mix: a temporary beside the target is written, fsynced and renamed over it, then the
/// folder is synced. A symlinked `path` updates the file it points to (the link stays), and the
/// file keeps its mode (`new_mode` when it is created). The temporary is removed when a step
/// fails; one left by a killed process is removed by [`remove_stale_temporaries`].
pub fn write_atomic(path: &Path, bytes: &[u8], new_mode: u32) -> std::io::Result<()> {
    use std::io::Write;
    use std::os::unix::fs::PermissionsExt;
    static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let target = match std::fs::canonicalize(path) {
        Ok(t) => t,
        Err(e) if e.kind() == ErrorKind::NotFound => path.to_path_buf(),
        Err(e) => return Err(e),
    };
    let mode = match std::fs::metadata(&target) {
        Ok(m) if m.is_file() => m.permissions().mode() & 0o7777,
        Ok(_) => {
            return Err(Error::new(
                ErrorKind::InvalidInput,
                "not a regular file (a folder, device or pipe)",
            ));
        }
        Err(_) => new_mode,
    };
    let tmp = temporary_name(
        &target,
        std::process::id(),
        COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
    )?;
    let written = (|| {
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&tmp)?;
        f.set_permissions(std::fs::Permissions::from_mode(mode))?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, &target)
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
        return written;
    }
    if let Some(dir) = target.parent().and_then(|d| std::fs::File::open(d).ok()) {
        // Persist the rename itself; a folder that cannot be synced is not an error.
        let _ = dir.sync_all();
    }
    Ok(())
}

/// `.NAME.tmp.PID.N` beside `target`: the prefix is what [`remove_stale_temporaries`] looks for.
fn temporary_name(target: &Path, pid: u32, n: u64) -> std::io::Result<std::path::PathBuf> {
    let name = target
        .file_name()
        .ok_or_else(|| Error::new(ErrorKind::InvalidInput, "a file name is needed"))?;
    Ok(target.with_file_name(format!(".{}.tmp.{pid}.{n}", name.to_string_lossy())))
}

/// Removes the temporaries [`write_atomic`] left beside `path` when its process was killed
/// mid-write; returns how many. Run at start, before the first write.
pub fn remove_stale_temporaries(path: &Path) -> usize {
    let target = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
    let (Some(dir), Some(name)) = (target.parent(), target.file_name()) else {
        return 0;
    };
    let prefix = format!(".{}.tmp.", name.to_string_lossy());
    let Ok(entries) = std::fs::read_dir(if dir.as_os_str().is_empty() {
        Path::new(".")
    } else {
        dir
    }) else {
        return 0;
    };
    entries
        .filter_map(Result::ok)
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
        .filter(|e| std::fs::remove_file(e.path()).is_ok())
        .count()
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

    #[test]
    fn atomic_writes_keep_mode_and_symlink_and_leave_no_temporaries() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().expect("temporary folder");
        let real = dir.path().join("real.yaml");
        let link = dir.path().join("link.yaml");
        write_atomic(&real, b"a: 1\n", 0o600).expect("create");
        let mode = |p: &Path| {
            std::fs::metadata(p)
                .map(|m| m.permissions().mode() & 0o777)
                .ok()
        };
        assert_eq!(mode(&real), Some(0o600));
        std::fs::set_permissions(&real, std::fs::Permissions::from_mode(0o640)).expect("chmod");
        std::os::unix::fs::symlink(&real, &link).expect("symlink");
        write_atomic(&link, b"a: 2\n", 0o600).expect("through the link");
        assert!(std::fs::symlink_metadata(&link).is_ok_and(|m| m.file_type().is_symlink()));
        assert_eq!(
            std::fs::read_to_string(&real).ok().as_deref(),
            Some("a: 2\n")
        );
        assert_eq!(mode(&real), Some(0o640));
        // A temporary of a killed writer is removed; the file itself is not.
        let stale = temporary_name(&real, 4_000_000, 7).expect("name");
        std::fs::write(&stale, "half").expect("stale temporary");
        assert_eq!(remove_stale_temporaries(&link), 1);
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .expect("list")
            .filter_map(|e| e.ok().map(|e| e.file_name()))
            .collect();
        assert_eq!(names.len(), 2, "{names:?}");
    }
}
