//! `nvs eval-poses EST GT [--json F]`: pose accuracy of an estimated poses.json against a reference one.

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};
use nalgebra::{Matrix3, Vector3};

use crate::geometry::Pose;
use crate::metrics::poses::{PoseSample, evaluate_poses, format_table};
use crate::scene::poses_json::{PoseEntry, read_poses_json};

#[derive(clap::Args, Debug)]
pub struct EvalPosesArgs {
    /// Estimated poses.json.
    pub estimated: PathBuf,
    /// Reference poses.json; every image in it is scored (missing estimates count as failures).
    pub reference: PathBuf,
    /// Also write the metrics as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

fn sample(entry: &PoseEntry) -> PoseSample {
    let m = entry.camera_to_world;
    let r_c2w = Matrix3::new(
        m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2],
    );
    let centre = Vector3::new(m[0][3], m[1][3], m[2][3]);
    let rotation = r_c2w.transpose();
    PoseSample {
        pose: Pose::from_centre(rotation, centre),
        focal: (entry.fx + entry.fy) / 2.0,
        width: entry.width as f64,
    }
}

fn file_name(file: &str) -> &str {
    Path::new(file)
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or(file)
}

/// How many entries carry each file name.
fn name_counts(entries: &[PoseEntry]) -> std::collections::HashMap<&str, usize> {
    let mut counts = std::collections::HashMap::new();
    for e in entries {
        *counts.entry(file_name(&e.file)).or_insert(0) += 1;
    }
    counts
}

/// For each reference entry, the estimated entry of the same image: same `file`, else the same file name
/// when that name is unique among the estimates and among the references (the two files may be relative
/// to different folders, but `train/r_0.png` and `test/r_0.png` are different images).
pub fn pair_entries<'a>(estimated: &'a [PoseEntry], reference: &[PoseEntry]) -> Vec<Option<&'a PoseEntry>> {
    let reference_names = name_counts(reference);
    let estimated_names = name_counts(estimated);
    reference
        .iter()
        .map(|r| {
            estimated.iter().find(|e| e.file == r.file).or_else(|| {
                let name = file_name(&r.file);
                let unique = reference_names.get(name) == Some(&1) && estimated_names.get(name) == Some(&1);
                unique
                    .then(|| estimated.iter().find(|e| file_name(&e.file) == name))
                    .flatten()
            })
        })
        .collect()
}

/// Reference files that share their file name with another reference file (so they match an estimate
/// only by their full `file`).
fn shared_names(reference: &[PoseEntry]) -> Vec<&str> {
    let counts = name_counts(reference);
    reference
        .iter()
        .map(|r| r.file.as_str())
        .filter(|f| counts[file_name(f)] > 1)
        .collect()
}

pub fn run(args: EvalPosesArgs) -> Result<()> {
    let estimated = read_poses_json(&args.estimated)?;
    let reference = read_poses_json(&args.reference)?;
    if reference.len() < 2 {
        bail!(
            "{} holds {} pose(s); at least two are needed to score pairs",
            args.reference.display(),
            reference.len()
        );
    }
    let matched = pair_entries(&estimated, &reference);
    let shared = shared_names(&reference);
    let ambiguity = if shared.is_empty() {
        String::new()
    } else {
        format!(
            "; {} reference images share their file name with another ({}, …), so they match only by their \
             full file: name the estimated images as the reference does, or give a reference of one folder",
            shared.len(),
            shared.iter().take(2).copied().collect::<Vec<_>>().join(", ")
        )
    };
    if matched.iter().all(|m| m.is_none()) {
        bail!(
            "no image of {} appears in {} (matched by file, then by file name){ambiguity}",
            args.reference.display(),
            args.estimated.display()
        );
    }
    let est: Vec<Option<PoseSample>> = matched.iter().map(|m| m.map(sample)).collect();
    let refs: Vec<PoseSample> = reference.iter().map(sample).collect();
    let metrics = evaluate_poses(&est, &refs);
    crate::outln!("{}", format_table(&metrics));
    let missing: Vec<&str> = reference
        .iter()
        .zip(&matched)
        .filter(|(_, m)| m.is_none())
        .map(|(r, _)| r.file.as_str())
        .collect();
    if !missing.is_empty() {
        crate::outln!("not registered: {}", missing.join(", "));
    }
    if !ambiguity.is_empty() && !missing.is_empty() {
        crate::errln!("note: {}", ambiguity.trim_start_matches("; "));
    }
    if let Some(path) = &args.json {
        crate::io::atomic::write_json(path, &metrics)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(file: &str) -> PoseEntry {
        let camera = crate::render::reference::test_camera(16, 16, 0);
        PoseEntry::from_camera(file, &camera)
    }

    #[test]
    fn a_file_name_matches_only_when_it_names_one_image_on_both_sides() {
        let reference = [
            entry("train/r_0.png"),
            entry("test/r_0.png"),
            entry("train/r_1.png"),
        ];
        let estimated = [entry("r_0.png"), entry("r_1.png"), entry("test/r_0.png")];
        let matched: Vec<Option<&str>> = pair_entries(&estimated, &reference)
            .iter()
            .map(|m| m.map(|e| e.file.as_str()))
            .collect();
        // train/r_0.png shares its name with test/r_0.png: only the full file matches.
        assert_eq!(matched, [None, Some("test/r_0.png"), Some("r_1.png")]);
        assert_eq!(shared_names(&reference), ["train/r_0.png", "test/r_0.png"]);
        // Two estimates of one name match neither.
        let doubled = [entry("a/r_1.png"), entry("b/r_1.png")];
        assert_eq!(pair_entries(&doubled, &reference[2..]), [None]);
    }
}
