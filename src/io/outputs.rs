//! Output folders that never lose a user's file: nvs lists what it writes into a folder in
//! `.nvs-outputs` there, and refuses to replace a file it did not write, or to write into a folder it reads.

use std::collections::BTreeSet;
use std::path::Path;

use anyhow::{Context, Result, bail};

/// The list of files nvs wrote into a folder, one path relative to it per line.
pub const MANIFEST: &str = ".nvs-outputs";

/// Claims `files` (paths relative to `dir`) for writing: errors, naming the file, when one exists and
/// nvs did not write it, or when `dir` is one of `inputs`; otherwise records them in the manifest first
/// (so an interrupted run can be rerun into the same folder) and creates `dir`.
pub fn claim_outputs<S: AsRef<str>>(dir: &Path, files: &[S], inputs: &[&Path]) -> Result<()> {
    if dir.exists() && !dir.is_dir() {
        bail!("{} exists and is not a folder", dir.display());
    }
    if is_one_of(dir, inputs) {
        bail!(
            "--out {} is an input folder of this command; choose another folder",
            dir.display()
        );
    }
    let manifest_path = dir.join(MANIFEST);
    let mut written: BTreeSet<String> = match std::fs::read_to_string(&manifest_path) {
        Ok(text) => text.lines().map(str::to_string).collect(),
        Err(_) => BTreeSet::new(),
    };
    for file in files {
        let file = file.as_ref();
        let path = dir.join(file);
        if path.exists() && !written.contains(file) {
            bail!(
                "{} exists and was not written by nvs; refusing to replace it (choose another --out, or \
                 move the file)",
                path.display()
            );
        }
    }
    written.extend(files.iter().map(|f| f.as_ref().to_string()));
    let mut text = written.into_iter().collect::<Vec<_>>().join("\n");
    text.push('\n');
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create folder {}", dir.display()))?;
    super::atomic::write_bytes(&manifest_path, text.as_bytes())
}

/// Whether `dir` exists and is the same folder as one of `inputs` (links and `..` resolved).
pub fn is_one_of(dir: &Path, inputs: &[&Path]) -> bool {
    let canonical = |p: &Path| std::fs::canonicalize(p).ok();
    canonical(dir).is_some_and(|out| inputs.iter().any(|input| canonical(input).as_ref() == Some(&out)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_nvs_did_not_write_is_never_claimed() {
        let dir = std::env::temp_dir().join(format!("nvs-outputs-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("photo.png"), b"user data").unwrap();
        let err = claim_outputs(&dir, &["photo.png"], &[]).unwrap_err();
        assert!(format!("{err:#}").contains("photo.png"), "{err:#}");
        assert_eq!(std::fs::read(dir.join("photo.png")).unwrap(), b"user data");
        // A file nvs claimed may be written again, by a second run too.
        claim_outputs(&dir, &["render.png"], &[]).unwrap();
        std::fs::write(dir.join("render.png"), b"render").unwrap();
        claim_outputs(&dir, &["render.png", "poses.json"], &[]).unwrap();
        // The folder a command reads is refused as its output.
        let err = claim_outputs(&dir, &["x.png"], &[dir.as_path()]).unwrap_err();
        assert!(format!("{err:#}").contains("input folder"), "{err:#}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
