//! Confinement of file names that come from inside run directories and data sets: a record's
//! `heatmap_file` or overlay, a frame id, a mask found in a data set. Such a name may only
//! reach files under its own directory: absolute names, `..` components and symlinks that
//! resolve outside are refused with an error naming the name, where it came from and the
//! directory it would leave. Names the operator types on the command line are not confined.

use std::path::{Component, Path, PathBuf};

/// A name that would leave its directory.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{what} `{name}` (named in {origin}) would leave {dir}: {reason}")]
pub struct Escape {
    pub what: String,
    pub name: String,
    pub origin: String,
    pub dir: String,
    pub reason: String,
}

/// Where a name came from, for the error.
#[derive(Debug, Clone, Copy)]
pub struct Origin<'a> {
    /// What the name is (`heatmap file`, `frame directory`, ...).
    pub what: &'a str,
    /// The file or folder that named it.
    pub origin: &'a Path,
}

fn escape(o: Origin<'_>, dir: &Path, name: &str, reason: &str) -> Escape {
    Escape {
        what: o.what.to_owned(),
        name: name.to_owned(),
        origin: o.origin.display().to_string(),
        dir: dir.display().to_string(),
        reason: reason.to_owned(),
    }
}

/// Check the spelling of a relative name: not empty, not absolute, no `..`, no root or
/// drive prefix. Does not touch the file system.
pub fn check_name(name: &str) -> Result<(), &'static str> {
    if name.is_empty() {
        return Err("the name is empty");
    }
    if name.contains('\0') {
        return Err("the name holds a NUL byte");
    }
    for c in Path::new(name).components() {
        match c {
            Component::Normal(_) | Component::CurDir => {}
            Component::ParentDir => return Err("it climbs out with `..`"),
            Component::RootDir | Component::Prefix(_) => return Err("it is an absolute path"),
        }
    }
    Ok(())
}

/// Resolve the relative `name` inside `dir`. The spelling is checked first; when the file
/// (or a folder on its way) exists, its real path after symlinks must stay under `dir`'s.
pub fn resolve(dir: &Path, name: &str, o: Origin<'_>) -> Result<PathBuf, Escape> {
    check_name(name).map_err(|reason| escape(o, dir, name, reason))?;
    let path = dir.join(name);
    within(dir, &path, o).map(|_| path)
}

/// Check that an existing `path` found under `dir` (by a directory scan, or joined from a
/// checked name) resolves inside `dir` after symlinks. A path that does not exist passes:
/// reading it fails on its own.
pub fn within(dir: &Path, path: &Path, o: Origin<'_>) -> Result<(), Escape> {
    let shown = path.strip_prefix(dir).unwrap_or(path).display().to_string();
    let Ok(real_dir) = dir.canonicalize() else { return Ok(()) };
    // The deepest existing ancestor of the path decides (a dangling leaf cannot be read).
    let mut probe = path.to_path_buf();
    loop {
        match probe.canonicalize() {
            Ok(real) if real.starts_with(&real_dir) => return Ok(()),
            Ok(real) => {
                let reason = format!("it resolves to {} through a symlink", real.display());
                return Err(escape(o, dir, &shown, &reason));
            }
            Err(_) if probe.pop() && probe.starts_with(dir) => continue,
            Err(_) => return Ok(()),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn o() -> Origin<'static> {
        Origin { what: "heatmap file", origin: Path::new("record.jsonl") }
    }

    #[test]
    fn spelling_is_checked() {
        assert!(check_name("heatmaps/a-0.npy").is_ok());
        assert!(check_name("./a").is_ok());
        assert_eq!(check_name("../a"), Err("it climbs out with `..`"));
        assert_eq!(check_name("a/../../b"), Err("it climbs out with `..`"));
        assert_eq!(check_name("/etc/passwd"), Err("it is an absolute path"));
        assert!(check_name("").is_err());
    }

    #[test]
    fn symlinks_out_are_refused_and_inside_accepted() {
        let outside = tempfile::tempdir().unwrap();
        std::fs::write(outside.path().join("secret"), b"x").unwrap();
        let run = tempfile::tempdir().unwrap();
        std::fs::create_dir(run.path().join("heatmaps")).unwrap();
        std::fs::write(run.path().join("heatmaps/ok.npy"), b"x").unwrap();
        std::os::unix::fs::symlink(outside.path().join("secret"), run.path().join("heatmaps/out.npy")).unwrap();
        std::os::unix::fs::symlink(outside.path(), run.path().join("frames")).unwrap();
        std::os::unix::fs::symlink(run.path().join("heatmaps/ok.npy"), run.path().join("alias.npy")).unwrap();
        assert!(resolve(run.path(), "heatmaps/ok.npy", o()).is_ok());
        assert!(resolve(run.path(), "alias.npy", o()).is_ok());
        let err = resolve(run.path(), "heatmaps/out.npy", o()).unwrap_err();
        assert!(err.to_string().contains("through a symlink"), "{err}");
        assert!(err.to_string().contains("named in record.jsonl"), "{err}");
        // A missing file behind a symlinked folder is refused too.
        assert!(resolve(run.path(), "frames/0/rgb.png", o()).is_err());
        assert!(resolve(run.path(), "missing/file", o()).is_ok());
        assert!(resolve(run.path(), "../x", o()).unwrap_err().to_string().contains("`..`"));
    }
}
