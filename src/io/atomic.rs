//! Every output is written to a temporary name beside its destination and renamed into place, so a
//! crash or Ctrl-C never leaves a half-written file.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

fn temporary_name(path: &Path) -> PathBuf {
    let mut name = path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(format!(".{}.tmp", std::process::id()));
    path.with_file_name(name)
}

/// Writes the bytes that `write` produces to `path` atomically, creating parent folders.
pub fn write_with(path: &Path, write: impl FnOnce(&mut dyn Write) -> Result<()>) -> Result<()> {
    write_set(vec![(path.to_path_buf(), Box::new(write))])
}

/// What a file of a set is filled with.
pub type Contents<'a> = Box<dyn FnOnce(&mut dyn Write) -> Result<()> + 'a>;

/// Writes a set of files that only make sense together (a COLMAP model's three files) all or none:
/// every file goes to its temporary name first and only when all of them are written are they renamed
/// into place, so a full disk or an error leaves the previous set (or none), never a mix.
pub fn write_set(files: Vec<(PathBuf, Contents<'_>)>) -> Result<()> {
    let mut written: Vec<(PathBuf, PathBuf)> = Vec::new();
    let mut result = Ok(());
    for (path, contents) in files {
        let tmp = temporary_name(&path);
        let file: Result<()> = (|| {
            if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
                std::fs::create_dir_all(parent)
                    .with_context(|| format!("cannot create folder {}", parent.display()))?;
            }
            let file =
                std::fs::File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
            let mut out = std::io::BufWriter::new(file);
            contents(&mut out)?;
            out.into_inner().map_err(|e| e.into_error())?.sync_all()?;
            Ok(())
        })();
        written.push((tmp, path.clone()));
        if let Err(e) = file {
            result = Err(e.context(format!("writing {}", path.display())));
            break;
        }
    }
    if result.is_ok() {
        for (tmp, path) in &written {
            if let Err(e) = std::fs::rename(tmp, path) {
                result = Err(anyhow::Error::from(e)
                    .context(format!("cannot rename {} to {}", tmp.display(), path.display()))
                    .context(format!("writing {}", path.display())));
                break;
            }
        }
    }
    // Whatever was not renamed into place (all of them after an error) is removed.
    for (tmp, _) in &written {
        let _ = std::fs::remove_file(tmp);
    }
    result
}

/// Writes `bytes` to `path` atomically.
pub fn write_bytes(path: &Path, bytes: &[u8]) -> Result<()> {
    write_with(path, |w| Ok(w.write_all(bytes)?))
}

/// Writes `value` as pretty JSON to `path` atomically.
pub fn write_json<T: serde::Serialize + ?Sized>(path: &Path, value: &T) -> Result<()> {
    write_with(path, |w| {
        serde_json::to_writer_pretty(&mut *w, value)?;
        Ok(w.write_all(b"\n")?)
    })
}

/// Saves an image (format from the extension) to `path` atomically.
pub fn save_image(path: &Path, image: &image::DynamicImage) -> Result<()> {
    let format = image::ImageFormat::from_path(path)
        .with_context(|| format!("unknown image format for {}", path.display()))?;
    write_with(path, |w| {
        let mut buf = std::io::Cursor::new(Vec::new());
        image.write_to(&mut buf, format)?;
        Ok(w.write_all(buf.get_ref())?)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A set whose last file fails (a full disk) leaves the previous set whole and no temporaries.
    #[test]
    fn a_set_is_written_all_or_none() {
        let dir = std::env::temp_dir().join(format!("nvs-atomic-set-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let set = |first: &'static str, fail: bool| -> Result<()> {
            write_set(vec![
                (
                    dir.join("a.txt"),
                    Box::new(move |w: &mut dyn Write| -> Result<()> { Ok(w.write_all(first.as_bytes())?) })
                        as Contents,
                ),
                (
                    dir.join("b.txt"),
                    Box::new(move |w: &mut dyn Write| -> Result<()> {
                        w.write_all(b"half")?;
                        anyhow::ensure!(!fail, "no space left on device");
                        Ok(w.write_all(first.as_bytes())?)
                    }) as Contents,
                ),
            ])
        };
        set("old", false).unwrap();
        let err = set("new", true).unwrap_err();
        assert!(format!("{err:#}").contains("b.txt"), "{err:#}");
        assert_eq!(std::fs::read_to_string(dir.join("a.txt")).unwrap(), "old");
        assert_eq!(std::fs::read_to_string(dir.join("b.txt")).unwrap(), "halfold");
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 2, "temporaries left");
        set("new", false).unwrap();
        assert_eq!(std::fs::read_to_string(dir.join("a.txt")).unwrap(), "new");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn writes_and_leaves_no_temporary() {
        let dir = std::env::temp_dir().join(format!("nvs-atomic-{}", std::process::id()));
        let path = dir.join("sub/out.json");
        write_json(&path, &serde_json::json!({"a": 1})).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap().trim(), "{\n  \"a\": 1\n}");
        let leftovers: Vec<_> = std::fs::read_dir(path.parent().unwrap())
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .file_name()
                    .to_string_lossy()
                    .ends_with(".tmp")
            })
            .collect();
        assert!(leftovers.is_empty());
        // A failing writer leaves neither the file nor a temporary behind.
        let bad = dir.join("bad.bin");
        assert!(write_with(&bad, |_| anyhow::bail!("boom")).is_err());
        assert!(!bad.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
