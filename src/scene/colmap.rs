//! COLMAP sparse models (`cameras`, `images`, `points3D`) in the text and the binary format: read and write.
//!
//! Layout and conventions are COLMAP's (`src/colmap/scene/reconstruction_io.cc`): an image's pose is the
//! world-to-camera rotation as a quaternion `qw qx qy qz` and the translation `t`, OpenCV camera axes.

use std::collections::BTreeMap;
use std::io::{BufRead, Read};
use std::path::Path;

use anyhow::{Context, Result, bail};

/// The COLMAP camera models: `(id, name, number of parameters)`.
const CAMERA_MODELS: [(i32, &str, usize); 18] = [
    (0, "SIMPLE_PINHOLE", 3),
    (1, "PINHOLE", 4),
    (2, "SIMPLE_RADIAL", 4),
    (3, "RADIAL", 5),
    (4, "OPENCV", 8),
    (5, "OPENCV_FISHEYE", 8),
    (6, "FULL_OPENCV", 12),
    (7, "FOV", 5),
    (8, "SIMPLE_RADIAL_FISHEYE", 4),
    (9, "RADIAL_FISHEYE", 5),
    (10, "THIN_PRISM_FISHEYE", 12),
    (11, "RAD_TAN_THIN_PRISM_FISHEYE", 16),
    (12, "SIMPLE_DIVISION", 4),
    (13, "DIVISION", 5),
    (14, "SIMPLE_FISHEYE", 3),
    (15, "FISHEYE", 4),
    (16, "EUCM", 6),
    (17, "EQUIRECTANGULAR", 2),
];

fn model_by_id(id: i32) -> Option<(&'static str, usize)> {
    CAMERA_MODELS.iter().find(|m| m.0 == id).map(|m| (m.1, m.2))
}

fn model_by_name(name: &str) -> Option<(i32, usize)> {
    CAMERA_MODELS.iter().find(|m| m.1 == name).map(|m| (m.0, m.2))
}

#[derive(Clone, Debug, PartialEq)]
pub struct ColmapCamera {
    pub id: u32,
    /// COLMAP's model name, e.g. `PINHOLE`, `SIMPLE_RADIAL`, `OPENCV`.
    pub model: String,
    pub width: u64,
    pub height: u64,
    pub params: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ColmapImage {
    pub id: u32,
    /// World-to-camera rotation, `[w, x, y, z]`.
    pub qvec: [f64; 4],
    /// World-to-camera translation.
    pub tvec: [f64; 3],
    pub camera_id: u32,
    pub name: String,
    /// Keypoints `(x, y)` and the id of their 3-D point (−1 when none).
    pub points2d: Vec<([f64; 2], i64)>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ColmapPoint {
    pub id: u64,
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    pub error: f64,
    /// `(image id, keypoint index)` pairs.
    pub track: Vec<(u32, u32)>,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct ColmapModel {
    pub cameras: BTreeMap<u32, ColmapCamera>,
    pub images: BTreeMap<u32, ColmapImage>,
    pub points: Vec<ColmapPoint>,
}

/// Which of the two encodings a model folder holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ColmapFormat {
    Text,
    Binary,
}

impl ColmapModel {
    /// The format found in `dir`: binary when `cameras.bin` and `images.bin` exist, else text when
    /// `cameras.txt` and `images.txt` exist.
    pub fn detect(dir: &Path) -> Option<ColmapFormat> {
        if dir.join("cameras.bin").is_file() && dir.join("images.bin").is_file() {
            Some(ColmapFormat::Binary)
        } else if dir.join("cameras.txt").is_file() && dir.join("images.txt").is_file() {
            Some(ColmapFormat::Text)
        } else {
            None
        }
    }

    /// Reads the model in `dir` (binary preferred). `points3D` is optional: a missing file gives no points.
    pub fn read(dir: &Path) -> Result<ColmapModel> {
        match Self::detect(dir) {
            Some(ColmapFormat::Binary) => Self::read_binary(dir),
            Some(ColmapFormat::Text) => Self::read_text(dir),
            None => bail!(
                "{} holds no COLMAP model (expected cameras.bin + images.bin or cameras.txt + images.txt)",
                dir.display()
            ),
        }
    }

    pub fn read_text(dir: &Path) -> Result<ColmapModel> {
        let cameras = read_cameras_text(&dir.join("cameras.txt"))?;
        let images = read_images_text(&dir.join("images.txt"))?;
        let points_path = dir.join("points3D.txt");
        let points = if points_path.is_file() {
            read_points_text(&points_path)?
        } else {
            Vec::new()
        };
        let model = ColmapModel {
            cameras,
            images,
            points,
        };
        model.check_references(dir)?;
        Ok(model)
    }

    pub fn read_binary(dir: &Path) -> Result<ColmapModel> {
        let cameras = read_binary_file(&dir.join("cameras.bin"), read_cameras_binary)?;
        let images = read_binary_file(&dir.join("images.bin"), read_images_binary)?;
        let points_path = dir.join("points3D.bin");
        let points = if points_path.is_file() {
            read_binary_file(&points_path, read_points_binary)?
        } else {
            Vec::new()
        };
        let model = ColmapModel {
            cameras,
            images,
            points,
        };
        model.check_references(dir)?;
        Ok(model)
    }

    fn check_references(&self, dir: &Path) -> Result<()> {
        for image in self.images.values() {
            anyhow::ensure!(
                self.cameras.contains_key(&image.camera_id),
                "{}: image {} (`{}`) uses camera {}, which is not in the cameras file",
                dir.display(),
                image.id,
                image.name,
                image.camera_id
            );
        }
        Ok(())
    }

    /// Writes `cameras.txt`, `images.txt` and `points3D.txt` into `dir`, all three or none
    /// ([`crate::io::atomic::write_set`]).
    pub fn write_text(&self, dir: &Path) -> Result<()> {
        use crate::io::atomic::{Contents, write_set};
        write_set(vec![
            (
                dir.join("cameras.txt"),
                Box::new(|w: &mut dyn std::io::Write| -> Result<()> {
                    writeln!(w, "# Camera list with one line of data per camera:")?;
                    writeln!(w, "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]")?;
                    writeln!(w, "# Number of cameras: {}", self.cameras.len())?;
                    for c in self.cameras.values() {
                        write!(w, "{} {} {} {}", c.id, c.model, c.width, c.height)?;
                        for p in &c.params {
                            write!(w, " {p}")?;
                        }
                        writeln!(w)?;
                    }
                    Ok(())
                }) as Contents,
            ),
            (
                dir.join("images.txt"),
                Box::new(|w: &mut dyn std::io::Write| -> Result<()> {
                    writeln!(w, "# Image list with two lines of data per image:")?;
                    writeln!(w, "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME")?;
                    writeln!(w, "#   POINTS2D[] as (X, Y, POINT3D_ID)")?;
                    writeln!(w, "# Number of images: {}", self.images.len())?;
                    for im in self.images.values() {
                        let [qw, qx, qy, qz] = im.qvec;
                        let [tx, ty, tz] = im.tvec;
                        writeln!(
                            w,
                            "{} {qw} {qx} {qy} {qz} {tx} {ty} {tz} {} {}",
                            im.id, im.camera_id, im.name
                        )?;
                        let line: Vec<String> = im
                            .points2d
                            .iter()
                            .map(|([x, y], id)| format!("{x} {y} {id}"))
                            .collect();
                        writeln!(w, "{}", line.join(" "))?;
                    }
                    Ok(())
                }) as Contents,
            ),
            (
                dir.join("points3D.txt"),
                Box::new(|w: &mut dyn std::io::Write| -> Result<()> {
                    writeln!(w, "# 3D point list with one line of data per point:")?;
                    writeln!(
                        w,
                        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"
                    )?;
                    writeln!(w, "# Number of points: {}", self.points.len())?;
                    for p in &self.points {
                        let [x, y, z] = p.xyz;
                        let [r, g, b] = p.rgb;
                        write!(w, "{} {x} {y} {z} {r} {g} {b} {}", p.id, p.error)?;
                        for (image, idx) in &p.track {
                            write!(w, " {image} {idx}")?;
                        }
                        writeln!(w)?;
                    }
                    Ok(())
                }) as Contents,
            ),
        ])
    }

    /// Writes `cameras.bin`, `images.bin` and `points3D.bin` into `dir`, all three or none.
    pub fn write_binary(&self, dir: &Path) -> Result<()> {
        use crate::io::atomic::{Contents, write_set};
        write_set(vec![
            (
                dir.join("cameras.bin"),
                Box::new(|w: &mut dyn std::io::Write| -> Result<()> {
                    w.write_all(&(self.cameras.len() as u64).to_le_bytes())?;
                    for c in self.cameras.values() {
                        let (model_id, n) = model_by_name(&c.model).with_context(|| {
                            format!("camera {}: unknown camera model `{}`", c.id, c.model)
                        })?;
                        anyhow::ensure!(
                            c.params.len() == n,
                            "camera {}: model {} takes {n} parameters, the camera has {}",
                            c.id,
                            c.model,
                            c.params.len()
                        );
                        w.write_all(&(c.id as i32).to_le_bytes())?;
                        w.write_all(&model_id.to_le_bytes())?;
                        w.write_all(&c.width.to_le_bytes())?;
                        w.write_all(&c.height.to_le_bytes())?;
                        for p in &c.params {
                            w.write_all(&p.to_le_bytes())?;
                        }
                    }
                    Ok(())
                }) as Contents,
            ),
            (
                dir.join("images.bin"),
                Box::new(|w: &mut dyn std::io::Write| -> Result<()> {
                    w.write_all(&(self.images.len() as u64).to_le_bytes())?;
                    for im in self.images.values() {
                        w.write_all(&(im.id as i32).to_le_bytes())?;
                        for v in im.qvec.iter().chain(&im.tvec) {
                            w.write_all(&v.to_le_bytes())?;
                        }
                        w.write_all(&(im.camera_id as i32).to_le_bytes())?;
                        w.write_all(im.name.as_bytes())?;
                        w.write_all(&[0])?;
                        w.write_all(&(im.points2d.len() as u64).to_le_bytes())?;
                        for ([x, y], id) in &im.points2d {
                            w.write_all(&x.to_le_bytes())?;
                            w.write_all(&y.to_le_bytes())?;
                            w.write_all(&id.to_le_bytes())?;
                        }
                    }
                    Ok(())
                }) as Contents,
            ),
            (
                dir.join("points3D.bin"),
                Box::new(|w: &mut dyn std::io::Write| -> Result<()> {
                    w.write_all(&(self.points.len() as u64).to_le_bytes())?;
                    for p in &self.points {
                        w.write_all(&p.id.to_le_bytes())?;
                        for v in &p.xyz {
                            w.write_all(&v.to_le_bytes())?;
                        }
                        w.write_all(&p.rgb)?;
                        w.write_all(&p.error.to_le_bytes())?;
                        w.write_all(&(p.track.len() as u64).to_le_bytes())?;
                        for (image, idx) in &p.track {
                            w.write_all(&(*image as i32).to_le_bytes())?;
                            w.write_all(&(*idx as i32).to_le_bytes())?;
                        }
                    }
                    Ok(())
                }) as Contents,
            ),
        ])
    }
}

/// The data lines of a text file with their 1-based line numbers, comments and blank lines dropped.
fn data_lines(path: &Path) -> Result<Vec<(usize, String)>> {
    let file = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in std::io::BufReader::new(file).lines().enumerate() {
        let line = line.with_context(|| format!("cannot read {} (line {})", path.display(), i + 1))?;
        out.push((i + 1, line));
    }
    Ok(out)
}

fn parse_field<T: std::str::FromStr>(
    path: &Path,
    line_no: usize,
    fields: &[&str],
    i: usize,
    what: &str,
) -> Result<T> {
    let field = fields.get(i).with_context(|| {
        format!(
            "{} line {line_no}: missing {what} (field {})",
            path.display(),
            i + 1
        )
    })?;
    field.parse().map_err(|_| {
        anyhow::anyhow!(
            "{} line {line_no}: {what} `{field}` is not a valid number",
            path.display()
        )
    })
}

fn is_skipped(line: &str) -> bool {
    let t = line.trim();
    t.is_empty() || t.starts_with('#')
}

fn read_cameras_text(path: &Path) -> Result<BTreeMap<u32, ColmapCamera>> {
    let mut cameras = BTreeMap::new();
    for (line_no, line) in data_lines(path)? {
        if is_skipped(&line) {
            continue;
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        let id: u32 = parse_field(path, line_no, &f, 0, "CAMERA_ID")?;
        let model = f
            .get(1)
            .with_context(|| format!("{} line {line_no}: missing MODEL", path.display()))?;
        let (_, n) = model_by_name(model).with_context(|| {
            format!(
                "{} line {line_no}: unknown camera model `{model}`",
                path.display()
            )
        })?;
        let width: u64 = parse_field(path, line_no, &f, 2, "WIDTH")?;
        let height: u64 = parse_field(path, line_no, &f, 3, "HEIGHT")?;
        anyhow::ensure!(
            f.len() == 4 + n,
            "{} line {line_no}: model {model} takes {n} parameters, the line has {}",
            path.display(),
            f.len().saturating_sub(4)
        );
        let params = (0..n)
            .map(|k| parse_field(path, line_no, &f, 4 + k, "camera parameter"))
            .collect::<Result<Vec<f64>>>()?;
        cameras.insert(
            id,
            ColmapCamera {
                id,
                model: model.to_string(),
                width,
                height,
                params,
            },
        );
    }
    Ok(cameras)
}

fn read_images_text(path: &Path) -> Result<BTreeMap<u32, ColmapImage>> {
    let lines = data_lines(path)?;
    let mut images = BTreeMap::new();
    let mut i = 0;
    while i < lines.len() {
        let (line_no, line) = &lines[i];
        i += 1;
        if is_skipped(line) {
            continue;
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        anyhow::ensure!(
            f.len() >= 10,
            "{} line {line_no}: an image line needs IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, found {} fields",
            path.display(),
            f.len()
        );
        let id: u32 = parse_field(path, *line_no, &f, 0, "IMAGE_ID")?;
        let mut q = [0.0; 4];
        for (k, v) in q.iter_mut().enumerate() {
            *v = parse_field(path, *line_no, &f, 1 + k, "quaternion component")?;
        }
        let mut t = [0.0; 3];
        for (k, v) in t.iter_mut().enumerate() {
            *v = parse_field(path, *line_no, &f, 5 + k, "translation component")?;
        }
        let camera_id: u32 = parse_field(path, *line_no, &f, 8, "CAMERA_ID")?;
        // Names may hold spaces: everything after CAMERA_ID.
        let name = line.split_whitespace().skip(9).collect::<Vec<_>>().join(" ");
        // The next line (possibly empty) holds the keypoints, as COLMAP reads it.
        let mut points2d = Vec::new();
        if let Some((pl_no, pl)) = lines.get(i) {
            i += 1;
            let p: Vec<&str> = pl.split_whitespace().collect();
            anyhow::ensure!(
                p.len().is_multiple_of(3),
                "{} line {pl_no}: POINTS2D must be triples (X Y POINT3D_ID), found {} values",
                path.display(),
                p.len()
            );
            for k in 0..p.len() / 3 {
                let x: f64 = parse_field(path, *pl_no, &p, 3 * k, "keypoint x")?;
                let y: f64 = parse_field(path, *pl_no, &p, 3 * k + 1, "keypoint y")?;
                let pid: i64 = parse_field(path, *pl_no, &p, 3 * k + 2, "POINT3D_ID")?;
                points2d.push(([x, y], pid));
            }
        }
        images.insert(
            id,
            ColmapImage {
                id,
                qvec: q,
                tvec: t,
                camera_id,
                name,
                points2d,
            },
        );
    }
    Ok(images)
}

fn read_points_text(path: &Path) -> Result<Vec<ColmapPoint>> {
    let mut points = Vec::new();
    for (line_no, line) in data_lines(path)? {
        if is_skipped(&line) {
            continue;
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        anyhow::ensure!(
            f.len() >= 8 && (f.len() - 8).is_multiple_of(2),
            "{} line {line_no}: a point line needs POINT3D_ID X Y Z R G B ERROR and (IMAGE_ID, POINT2D_IDX) pairs, \
             found {} fields",
            path.display(),
            f.len()
        );
        let id: u64 = parse_field(path, line_no, &f, 0, "POINT3D_ID")?;
        let xyz = [
            parse_field(path, line_no, &f, 1, "X")?,
            parse_field(path, line_no, &f, 2, "Y")?,
            parse_field(path, line_no, &f, 3, "Z")?,
        ];
        let rgb = [
            parse_field(path, line_no, &f, 4, "R")?,
            parse_field(path, line_no, &f, 5, "G")?,
            parse_field(path, line_no, &f, 6, "B")?,
        ];
        let error: f64 = parse_field(path, line_no, &f, 7, "ERROR")?;
        let track = (0..(f.len() - 8) / 2)
            .map(|k| {
                Ok((
                    parse_field(path, line_no, &f, 8 + 2 * k, "IMAGE_ID")?,
                    parse_field(path, line_no, &f, 9 + 2 * k, "POINT2D_IDX")?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        points.push(ColmapPoint {
            id,
            xyz,
            rgb,
            error,
            track,
        });
    }
    Ok(points)
}

/// Reads a whole binary file and parses it with `parse`, naming the file (and the byte offset of a
/// truncation) in errors, and rejecting trailing bytes.
fn read_binary_file<T>(path: &Path, parse: impl FnOnce(&mut ByteReader) -> Result<T>) -> Result<T> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut reader = ByteReader { bytes: &bytes, at: 0 };
    let value = parse(&mut reader)
        .with_context(|| format!("{} is not a valid COLMAP binary file", path.display()))?;
    anyhow::ensure!(
        reader.at == bytes.len(),
        "{}: {} bytes left over after the last record",
        path.display(),
        bytes.len() - reader.at
    );
    Ok(value)
}

struct ByteReader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl ByteReader<'_> {
    fn take<const N: usize>(&mut self) -> Result<[u8; N]> {
        let mut out = [0u8; N];
        (&self.bytes[self.at.min(self.bytes.len())..])
            .read_exact(&mut out)
            .map_err(|_| anyhow::anyhow!("file ends early (at byte {}, {} more needed)", self.at, N))?;
        self.at += N;
        Ok(out)
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take()?))
    }
    fn i64(&mut self) -> Result<i64> {
        Ok(i64::from_le_bytes(self.take()?))
    }
    fn i32(&mut self) -> Result<i32> {
        Ok(i32::from_le_bytes(self.take()?))
    }
    fn f64(&mut self) -> Result<f64> {
        Ok(f64::from_le_bytes(self.take()?))
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take::<1>()?[0])
    }
    /// A count that must fit in the remaining bytes at `min_record` bytes each (guards against
    /// allocating for a garbage count).
    fn count(&mut self, min_record: usize, what: &str) -> Result<usize> {
        let at = self.at;
        let n = self.u64()?;
        let left = (self.bytes.len() - self.at) as u64;
        anyhow::ensure!(
            n.saturating_mul(min_record as u64) <= left,
            "{what} count {n} at byte {at} does not fit in the {left} bytes that follow"
        );
        Ok(n as usize)
    }
    fn id32(&mut self, what: &str) -> Result<u32> {
        let at = self.at;
        let v = self.i32()?;
        u32::try_from(v).map_err(|_| anyhow::anyhow!("negative {what} {v} at byte {at}"))
    }
}

fn read_cameras_binary(r: &mut ByteReader) -> Result<BTreeMap<u32, ColmapCamera>> {
    let n = r.count(24, "camera")?;
    let mut cameras = BTreeMap::new();
    for _ in 0..n {
        let id = r.id32("camera id")?;
        let at = r.at;
        let model_id = r.i32()?;
        let (model, n_params) = model_by_id(model_id)
            .with_context(|| format!("camera {id}: unknown camera model id {model_id} at byte {at}"))?;
        let width = r.u64()?;
        let height = r.u64()?;
        let params = (0..n_params).map(|_| r.f64()).collect::<Result<Vec<_>>>()?;
        cameras.insert(
            id,
            ColmapCamera {
                id,
                model: model.to_string(),
                width,
                height,
                params,
            },
        );
    }
    Ok(cameras)
}

fn read_images_binary(r: &mut ByteReader) -> Result<BTreeMap<u32, ColmapImage>> {
    let n = r.count(69, "image")?;
    let mut images = BTreeMap::new();
    for _ in 0..n {
        let id = r.id32("image id")?;
        let qvec = [r.f64()?, r.f64()?, r.f64()?, r.f64()?];
        let tvec = [r.f64()?, r.f64()?, r.f64()?];
        let camera_id = r.id32("camera id")?;
        let mut name = Vec::new();
        loop {
            match r.u8()? {
                0 => break,
                c => name.push(c),
            }
        }
        let name = String::from_utf8(name).map_err(|_| anyhow::anyhow!("image {id}: name is not UTF-8"))?;
        let n_points = r.count(24, "keypoint")?;
        let mut points2d = Vec::with_capacity(n_points);
        for _ in 0..n_points {
            let x = r.f64()?;
            let y = r.f64()?;
            points2d.push(([x, y], r.i64()?));
        }
        images.insert(
            id,
            ColmapImage {
                id,
                qvec,
                tvec,
                camera_id,
                name,
                points2d,
            },
        );
    }
    Ok(images)
}

fn read_points_binary(r: &mut ByteReader) -> Result<Vec<ColmapPoint>> {
    let n = r.count(43, "point")?;
    let mut points = Vec::with_capacity(n);
    for _ in 0..n {
        let id = r.u64()?;
        let xyz = [r.f64()?, r.f64()?, r.f64()?];
        let rgb = [r.u8()?, r.u8()?, r.u8()?];
        let error = r.f64()?;
        let len = r.count(8, "track")?;
        let track = (0..len)
            .map(|_| Ok((r.id32("track image id")?, r.id32("track keypoint index")?)))
            .collect::<Result<Vec<_>>>()?;
        points.push(ColmapPoint {
            id,
            xyz,
            rgb,
            error,
            track,
        });
    }
    Ok(points)
}
