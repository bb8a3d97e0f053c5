//! PLY files: the standard 3DGS layout for Gaussians and coloured point clouds, binary little-endian.
//!
//! 3DGS layout (graphdeco `GaussianModel.save_ply`): `x y z nx ny nz f_dc_0..2 f_rest_0..44 opacity
//! scale_0..2 rot_0..3`, all float; log scales, pre-sigmoid opacity, quaternion `w x y z`, and `f_rest`
//! stored channel by channel: `f_rest_{c·(K−1) + (k−1)}` is coefficient `k ≥ 1` of channel `c`.
//! Our [`Gaussians`] are coefficient-major with RGB innermost, so the two are converted here.

use std::io::BufReader;
use std::path::Path;

use anyhow::{Context, Result, bail};
use ply_rs_bw::parser::{Parser, Reader};
use ply_rs_bw::ply::{
    Addable, ElementDef, Encoding, Header, Property, PropertyAccess, PropertyAccessResult, PropertyDef,
    PropertyType, ScalarType,
};
use ply_rs_bw::writer::Writer;

use crate::point_cloud::PointCloud;
use crate::render::gaussians::{Gaussians, sh_coeffs};

/// Fixed slots: x y z nx ny nz f_dc_0..2 opacity scale_0..2 rot_0..3, then f_rest_0..44.
const FIXED: [&str; 17] = [
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
    "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
];
const MAX_REST: usize = 45;

fn slot(name: &str) -> Option<usize> {
    if let Some(i) = FIXED.iter().position(|&n| n == name) {
        return Some(i);
    }
    let k: usize = name.strip_prefix("f_rest_")?.parse().ok()?;
    (k < MAX_REST).then_some(FIXED.len() + k)
}

/// One vertex of a 3DGS PLY, stored by slot.
struct SplatRow([f32; FIXED.len() + MAX_REST]);

impl PropertyAccess for SplatRow {
    fn new() -> Self {
        SplatRow([0.0; FIXED.len() + MAX_REST])
    }
    fn set_property(&mut self, name: &str, property: Property) -> PropertyAccessResult {
        match slot(name) {
            None => PropertyAccessResult::Ignored,
            Some(i) => match property {
                Property::Float(v) => {
                    self.0[i] = v;
                    PropertyAccessResult::Set
                }
                Property::Double(v) => {
                    self.0[i] = v as f32;
                    PropertyAccessResult::Set
                }
                _ => PropertyAccessResult::UnsupportedType,
            },
        }
    }
    fn get_float(&self, name: &str) -> Option<f32> {
        slot(name).map(|i| self.0[i])
    }
}

fn vertex_header(properties: &[(String, ScalarType)], count: usize) -> Header {
    let mut header = Header::new();
    header.encoding = Encoding::BinaryLittleEndian;
    let mut vertex = ElementDef::new("vertex".to_string());
    for (name, ty) in properties {
        vertex
            .properties
            .add(PropertyDef::new(name.clone(), PropertyType::Scalar(ty.clone())));
    }
    vertex.count = count;
    header.elements.add(vertex);
    header
}

/// Writes the rows as they are made: a model's rows are about its size again, not to be held whole
/// beside it.
fn write_vertices<E: PropertyAccess>(
    path: &Path,
    header: &Header,
    rows: impl Iterator<Item = E>,
) -> Result<()> {
    crate::io::atomic::write_with(path, |mut w| {
        let w = &mut w;
        let writer = Writer::<E>::new();
        writer.write_header(w, header)?;
        let element = &header.elements["vertex"];
        for row in rows {
            writer.write_little_endian_element(w, &row, element)?;
        }
        Ok(())
    })
}

/// Writes `gaussians` in the standard 3DGS layout with all 45 `f_rest` (zeros above its SH degree),
/// the layout common splat viewers expect.
pub fn write_gaussians(path: &Path, gaussians: &Gaussians) -> Result<()> {
    write_gaussians_with_sh_degree(path, gaussians, 3)
}

/// The header comment that names the training step of a run's snapshot.
const STEP_COMMENT: &str = "nvs step ";

/// Writes a run's snapshot: the layout of [`write_gaussians`], with the training step in a header
/// comment, so whoever shows the file knows which step it holds without a second file that could be
/// of another step.
pub fn write_gaussians_of_step(path: &Path, gaussians: &Gaussians, step: u64) -> Result<()> {
    write_gaussians_inner(path, gaussians, 3, Some(step))
}

/// The training step a snapshot's header names, when it names one.
pub fn read_step(path: &Path) -> Result<Option<u64>> {
    let file = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let header = Parser::<SplatRow>::new()
        .read_header(&mut Reader::new(BufReader::new(file)))
        .with_context(|| format!("{} has no valid PLY header", path.display()))?;
    Ok(header
        .comments
        .iter()
        .find_map(|c| c.strip_prefix(STEP_COMMENT)?.trim().parse().ok()))
}

/// Writes the 3DGS layout with the `f_rest` of `sh_degree` (`3·((d+1)² − 1)` of them): lower than the
/// Gaussians' degree drops the higher bands, higher pads them with zeros.
pub fn write_gaussians_with_sh_degree(path: &Path, gaussians: &Gaussians, sh_degree: u32) -> Result<()> {
    write_gaussians_inner(path, gaussians, sh_degree, None)
}

fn write_gaussians_inner(
    path: &Path,
    gaussians: &Gaussians,
    sh_degree: u32,
    step: Option<u64>,
) -> Result<()> {
    gaussians
        .validate()
        .with_context(|| format!("cannot write {}", path.display()))?;
    anyhow::ensure!(sh_degree <= 3, "SH degree {sh_degree} is above 3");
    let k_in = gaussians.sh_stride();
    let k_out = sh_coeffs(sh_degree);
    let mut names: Vec<(String, ScalarType)> = FIXED[..9]
        .iter()
        .map(|n| (n.to_string(), ScalarType::Float))
        .collect();
    names.extend((0..3 * (k_out - 1)).map(|i| (format!("f_rest_{i}"), ScalarType::Float)));
    names.extend(FIXED[9..].iter().map(|n| (n.to_string(), ScalarType::Float)));
    let mut header = vertex_header(&names, gaussians.len());
    header
        .comments
        .extend(step.map(|step| format!("{STEP_COMMENT}{step}")));
    let rows = (0..gaussians.len()).map(|i| {
        let mut row = SplatRow::new();
        let v = &mut row.0;
        v[0..3].copy_from_slice(&gaussians.means[i]);
        // Normals stay zero, as graphdeco writes them.
        let sh = &gaussians.sh[i * k_in * 3..(i + 1) * k_in * 3];
        v[6..9].copy_from_slice(&sh[0..3]);
        v[9] = gaussians.raw_opacities[i];
        v[10..13].copy_from_slice(&gaussians.log_scales[i]);
        v[13..17].copy_from_slice(&gaussians.quats[i]);
        for c in 0..3 {
            for k in 1..k_out.min(k_in) {
                v[FIXED.len() + c * (k_out - 1) + (k - 1)] = sh[k * 3 + c];
            }
        }
        row
    });
    write_vertices(path, &header, rows)
}

/// Reads the header and the `vertex` element of a PLY into rows of type `E`.
fn read_vertices<E: PropertyAccess>(path: &Path) -> Result<(Header, Vec<E>)> {
    let file = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut reader = Reader::new(BufReader::new(file));
    let parser = Parser::<E>::new();
    let header = parser
        .read_header(&mut reader)
        .with_context(|| format!("{} has no valid PLY header", path.display()))?;
    let mut rows = None;
    for (name, element) in &header.elements {
        let list = parser
            .read_payload_for_element(&mut reader, element, &header)
            .with_context(|| format!("{}: cannot read the `{name}` element", path.display()))?;
        if name == "vertex" {
            rows = Some(list);
            break;
        }
    }
    let rows = rows.with_context(|| format!("{} has no `vertex` element", path.display()))?;
    Ok((header, rows))
}

fn property_names(header: &Header) -> Vec<String> {
    header
        .elements
        .get("vertex")
        .map(|e| e.properties.keys().cloned().collect())
        .unwrap_or_default()
}

/// Reads a 3DGS PLY (float or double properties, any order; `f_rest` count 0, 9, 24 or 45 sets the SH
/// degree; normals optional).
pub fn read_gaussians(path: &Path) -> Result<Gaussians> {
    let file = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let header = Parser::<SplatRow>::new()
        .read_header(&mut Reader::new(BufReader::new(file)))
        .with_context(|| format!("{} has no valid PLY header", path.display()))?;
    let names = property_names(&header);
    anyhow::ensure!(!names.is_empty(), "{} has no `vertex` element", path.display());
    for required in FIXED.iter().filter(|n| !n.starts_with('n')) {
        anyhow::ensure!(
            names.iter().any(|n| n == required),
            "{} is not a 3DGS PLY: the vertex element has no `{required}` property",
            path.display()
        );
    }
    let n_rest = names.iter().filter(|n| n.starts_with("f_rest_")).count();
    let sh_degree = match n_rest {
        0 => 0,
        9 => 1,
        24 => 2,
        45 => 3,
        other => bail!(
            "{} has {other} f_rest properties; expected 0, 9, 24 or 45 (SH degree 0–3)",
            path.display()
        ),
    };
    for i in 0..n_rest {
        anyhow::ensure!(
            names.iter().any(|n| *n == format!("f_rest_{i}")),
            "{}: f_rest_{i} is missing (the f_rest properties must be numbered 0..{})",
            path.display(),
            n_rest - 1
        );
    }
    let (_, rows) = read_vertices::<SplatRow>(path)?;
    let k = sh_coeffs(sh_degree);
    let mut g = Gaussians {
        sh_degree,
        ..Default::default()
    };
    g.means.reserve(rows.len());
    g.sh.reserve(rows.len() * k * 3);
    for row in &rows {
        let v = &row.0;
        g.means.push([v[0], v[1], v[2]]);
        g.raw_opacities.push(v[9]);
        g.log_scales.push([v[10], v[11], v[12]]);
        g.quats.push([v[13], v[14], v[15], v[16]]);
        g.sh.extend_from_slice(&v[6..9]);
        for kk in 1..k {
            for c in 0..3 {
                g.sh.push(v[FIXED.len() + c * (k - 1) + (kk - 1)]);
            }
        }
    }
    g.validate().with_context(|| format!("{}", path.display()))?;
    drop_impossible_rows(path, g)
}

/// Why Gaussian `i` cannot be rendered, if it cannot: a value that is not finite, a zero quaternion,
/// a position or scale no scene has (a file in the wrong byte order reads as such numbers).
fn row_problem(g: &Gaussians, i: usize) -> Option<&'static str> {
    let k = g.sh_stride() * 3;
    let finite = g.means[i]
        .iter()
        .chain(&g.log_scales[i])
        .chain(&g.quats[i])
        .all(|v| v.is_finite())
        && g.raw_opacities[i].is_finite()
        && g.sh[i * k..(i + 1) * k].iter().all(|v| v.is_finite());
    if !finite {
        return Some("a value that is not finite");
    }
    if g.quats[i].iter().map(|q| q * q).sum::<f32>() < 1e-12 {
        return Some("a zero quaternion");
    }
    if g.means[i].iter().any(|v| v.abs() > 1e12) {
        return Some("a position beyond 1e12");
    }
    if g.log_scales[i].iter().any(|&l| l > 30.0) {
        return Some("a scale beyond e^30");
    }
    None
}

/// Drops the rows that cannot be rendered, with a warning that counts them; fails when they are most
/// of the file (the layout or byte order is then wrong, not a few rows).
fn drop_impossible_rows(path: &Path, g: Gaussians) -> Result<Gaussians> {
    let problems: Vec<Option<&str>> = (0..g.len()).map(|i| row_problem(&g, i)).collect();
    let bad: Vec<(usize, &str)> = problems
        .iter()
        .enumerate()
        .filter_map(|(i, p)| p.map(|p| (i, p)))
        .collect();
    if bad.is_empty() {
        return Ok(g);
    }
    let examples = bad
        .iter()
        .take(3)
        .map(|(i, p)| format!("row {i}: {p}"))
        .collect::<Vec<_>>()
        .join("; ");
    if 2 * bad.len() > g.len() {
        bail!(
            "{}: {} of its {} Gaussians cannot be rendered ({examples}); is it a 3DGS PLY in the layout and \
             byte order its header declares?",
            path.display(),
            bad.len(),
            g.len()
        );
    }
    crate::errln!(
        "warning: {}: dropped {} of {} Gaussians that cannot be rendered ({examples})",
        path.display(),
        bad.len(),
        g.len()
    );
    Ok(g.select((0..g.len()).filter(|&i| problems[i].is_none())))
}

/// One vertex of a point-cloud PLY.
struct PointRow {
    xyz: [f32; 3],
    rgb: [u8; 3],
    rgb_float: [f32; 3],
}

impl PropertyAccess for PointRow {
    fn new() -> Self {
        PointRow {
            xyz: [0.0; 3],
            rgb: [0; 3],
            rgb_float: [0.0; 3],
        }
    }
    fn set_property(&mut self, name: &str, property: Property) -> PropertyAccessResult {
        let axis = match name {
            "x" => Some(0),
            "y" => Some(1),
            "z" => Some(2),
            _ => None,
        };
        let channel = match name {
            "red" | "r" => Some(0),
            "green" | "g" => Some(1),
            "blue" | "b" => Some(2),
            _ => None,
        };
        match (axis, channel, property) {
            (Some(i), _, Property::Float(v)) => self.xyz[i] = v,
            (Some(i), _, Property::Double(v)) => self.xyz[i] = v as f32,
            (_, Some(c), Property::UChar(v)) => self.rgb[c] = v,
            (_, Some(c), Property::UShort(v)) => self.rgb[c] = (v >> 8) as u8,
            (_, Some(c), Property::Float(v)) => self.rgb_float[c] = v,
            (None, None, _) => return PropertyAccessResult::Ignored,
            _ => return PropertyAccessResult::UnsupportedType,
        }
        PropertyAccessResult::Set
    }
    fn get_float(&self, name: &str) -> Option<f32> {
        match name {
            "x" => Some(self.xyz[0]),
            "y" => Some(self.xyz[1]),
            "z" => Some(self.xyz[2]),
            _ => None,
        }
    }
    fn get_uchar(&self, name: &str) -> Option<u8> {
        match name {
            "red" => Some(self.rgb[0]),
            "green" => Some(self.rgb[1]),
            "blue" => Some(self.rgb[2]),
            _ => None,
        }
    }
}

/// Writes `points` as `x y z` float and `red green blue` uchar.
pub fn write_point_cloud(path: &Path, points: &PointCloud) -> Result<()> {
    anyhow::ensure!(
        points.positions.len() == points.colors.len(),
        "cannot write {}: {} positions but {} colours",
        path.display(),
        points.positions.len(),
        points.colors.len()
    );
    let names: Vec<(String, ScalarType)> = [
        ("x", ScalarType::Float),
        ("y", ScalarType::Float),
        ("z", ScalarType::Float),
    ]
    .into_iter()
    .chain([
        ("red", ScalarType::UChar),
        ("green", ScalarType::UChar),
        ("blue", ScalarType::UChar),
    ])
    .map(|(n, t)| (n.to_string(), t))
    .collect();
    let header = vertex_header(&names, points.len());
    let rows = points
        .positions
        .iter()
        .zip(&points.colors)
        .map(|(&xyz, &rgb)| PointRow {
            xyz,
            rgb,
            rgb_float: [0.0; 3],
        });
    write_vertices(path, &header, rows)
}

/// Reads a point-cloud PLY: `x y z` (float or double) and colours as uchar `red green blue` (also
/// ushort, or float in [0, 1]). Without colour properties every point is mid-grey (128).
pub fn read_point_cloud(path: &Path) -> Result<PointCloud> {
    let (header, rows) = read_vertices::<PointRow>(path)?;
    let names = property_names(&header);
    for axis in ["x", "y", "z"] {
        anyhow::ensure!(
            names.iter().any(|n| n == axis),
            "{}: the vertex element has no `{axis}` property",
            path.display()
        );
    }
    let colour_type = header.elements["vertex"]
        .properties
        .iter()
        .find(|(n, _)| matches!(n.as_str(), "red" | "r"))
        .map(|(_, p)| p.data_type.clone());
    let float_colours = matches!(colour_type, Some(PropertyType::Scalar(ScalarType::Float)));
    let colors = rows
        .iter()
        .map(|r| match (colour_type.is_some(), float_colours) {
            (false, _) => [128; 3],
            (true, true) => r.rgb_float.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8),
            (true, false) => r.rgb,
        })
        .collect();
    Ok(PointCloud {
        positions: rows.iter().map(|r| r.xyz).collect(),
        colors,
    })
}
