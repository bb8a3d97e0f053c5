//! Training checkpoints: one safetensors file holding every parameter group and its two Adam moments
//! (f32, the live rows only), each Gaussian's largest screen radius since the last refinement (u32, so
//! that a resumed run relocates what the straight run would), the pose refiner (residuals, their Adam
//! state and step counts, f64/u64), and the step, the Gaussian count, the SH degree, the scene's
//! length unit and the wall time of the run's stages so far in the metadata. Random numbers are
//! derived from the run's seed and the step, so the step restores them too. Written atomically.

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result, bail, ensure};
use safetensors::tensor::{Dtype, Metadata, TensorInfo};

use super::params::{GROUPS, HostGroups, TrainParams, group_stride};
use super::pose::PoseRefiner;
use crate::gpu::GpuContext;

const FORMAT: &str = "nvs-train-checkpoint-1";
const RADII: &str = "state.screen_radii";
/// The tensor names' prefixes of the three sets of each group, in the order of [`Groups::Host`] and
/// [`TrainParams::download_tensor`]: the parameters, Adam's first and second moments.
const SETS: [&str; 3] = ["param", "exp_avg", "exp_avg_sq"];

/// Writes a tensor's bytes and says how many it wrote.
type WriteBytes<'a> = Box<dyn FnOnce(&mut dyn Write) -> Result<usize> + 'a>;

/// A tensor of the file; its bytes are made only when they are written.
struct Entry<'a> {
    name: String,
    dtype: Dtype,
    shape: Vec<usize>,
    write: WriteBytes<'a>,
}

impl<'a> Entry<'a> {
    fn borrowed(name: String, dtype: Dtype, shape: Vec<usize>, bytes: &'a [u8]) -> Self {
        Entry {
            name,
            dtype,
            shape,
            write: Box::new(move |w| {
                w.write_all(bytes)?;
                Ok(bytes.len())
            }),
        }
    }

    fn len(&self) -> usize {
        self.shape.iter().product::<usize>() * self.dtype.bitsize() / 8
    }
}

/// Streams `entries` into `w` as the safetensors file `safetensors::serialize` would make of them
/// (tensors by descending dtype, then name; the header built and checked by the crate), each tensor's
/// bytes made as it is written: neither the serialised file nor, from the GPU, a host copy of every
/// tensor is held at once (each would be another 0.5 GB at the default cap of Gaussians).
fn write_safetensors(
    w: &mut dyn Write,
    mut entries: Vec<Entry<'_>>,
    metadata: HashMap<String, String>,
) -> Result<()> {
    entries.sort_by(|left, right| right.dtype.cmp(&left.dtype).then(left.name.cmp(&right.name)));
    let mut offset = 0;
    let infos = entries
        .iter()
        .map(|entry| {
            let end = offset + entry.len();
            let info = TensorInfo {
                dtype: entry.dtype,
                shape: entry.shape.clone(),
                data_offsets: (offset, end),
            };
            offset = end;
            (entry.name.clone(), info)
        })
        .collect();
    let mut header = serde_json::to_string(&Metadata::new(Some(metadata), infos)?)?.into_bytes();
    header.resize(header.len().next_multiple_of(8), b' ');
    w.write_all(&(header.len() as u64).to_le_bytes())?;
    w.write_all(&header)?;
    for entry in entries {
        let len = entry.len();
        let written = (entry.write)(w)?;
        ensure!(
            written == len,
            "tensor `{}` has {written} bytes, its shape {:?} {len}",
            entry.name,
            entry.shape,
        );
    }
    Ok(())
}

/// Where the parameter groups and their moments of a checkpoint file come from.
pub enum Groups<'a> {
    /// Host copies: the parameters, the first and the second moments.
    Host([&'a HostGroups; 3]),
    /// The trainer's buffers, each tensor downloaded as it is written.
    Gpu(&'a GpuContext, &'a TrainParams),
}

/// What a checkpoint file holds besides the parameter groups and their moments (the fields of
/// [`Checkpoint`]).
pub struct CheckpointHead<'a> {
    pub step: u64,
    pub count: u32,
    pub sh_degree: u32,
    pub poses: &'a PoseRefiner,
    pub scene_length: Option<f32>,
    pub screen_radii: Option<&'a [u32]>,
    pub train_seconds: Option<f64>,
    pub cameras_seconds: Option<f64>,
}

/// Writes a checkpoint file atomically: `head` and the groups from `groups`.
pub fn write(path: &Path, head: &CheckpointHead<'_>, groups: Groups<'_>) -> Result<()> {
    let count = head.count as usize;
    let cams = head.poses.residuals.len();
    let flat =
        |rows: Vec<&[f64]>| -> Vec<u8> { rows.concat().iter().flat_map(|v| v.to_le_bytes()).collect() };
    let pose_bytes = [
        (
            "pose.residuals",
            flat(head.poses.residuals.iter().map(|r| &r[..]).collect()),
        ),
        (
            "pose.exp_avg",
            flat(head.poses.adam.iter().map(|a| &a.exp_avg[..]).collect()),
        ),
        (
            "pose.exp_avg_sq",
            flat(head.poses.adam.iter().map(|a| &a.exp_avg_sq[..]).collect()),
        ),
    ];
    let steps: Vec<u8> = head.poses.steps.iter().flat_map(|v| v.to_le_bytes()).collect();
    let mut entries = Vec::new();
    for (gi, &g) in GROUPS.iter().enumerate() {
        let stride = group_stride(g, head.sh_degree) as usize;
        for (set, prefix) in SETS.into_iter().enumerate() {
            let name = format!("{prefix}.{}", g.name());
            let shape = vec![count, stride];
            entries.push(match groups {
                Groups::Host(sets) => {
                    Entry::borrowed(name, Dtype::F32, shape, bytemuck::cast_slice(&sets[set][gi]))
                }
                Groups::Gpu(ctx, params) => Entry {
                    name,
                    dtype: Dtype::F32,
                    shape,
                    write: Box::new(move |w| {
                        let values = params.download_tensor(ctx, set, gi);
                        w.write_all(bytemuck::cast_slice(&values))?;
                        Ok(4 * values.len())
                    }),
                },
            });
        }
    }
    for (name, bytes) in &pose_bytes {
        entries.push(Entry::borrowed(
            name.to_string(),
            Dtype::F64,
            vec![cams, 9],
            bytes,
        ));
    }
    if let Some(radii) = head.screen_radii {
        ensure!(
            radii.len() == count,
            "{} screen radii for {count} Gaussians",
            radii.len()
        );
        entries.push(Entry::borrowed(
            RADII.to_string(),
            Dtype::U32,
            vec![count],
            bytemuck::cast_slice(radii),
        ));
    }
    entries.push(Entry::borrowed(
        "pose.steps".to_string(),
        Dtype::U64,
        vec![cams],
        &steps,
    ));
    let mut metadata = HashMap::from([
        ("format".to_string(), FORMAT.to_string()),
        ("step".to_string(), head.step.to_string()),
        ("count".to_string(), head.count.to_string()),
        ("sh_degree".to_string(), head.sh_degree.to_string()),
    ]);
    // `{:?}` writes the shortest text that parses back to the same float.
    for (key, value) in [
        ("scene_length", head.scene_length.map(|l| format!("{l:?}"))),
        ("train_seconds", head.train_seconds.map(|s| format!("{s:?}"))),
        ("cameras_seconds", head.cameras_seconds.map(|s| format!("{s:?}"))),
    ] {
        if let Some(value) = value {
            metadata.insert(key.to_string(), value);
        }
    }
    crate::io::atomic::write_with(path, |w| write_safetensors(w, entries, metadata))
}

/// Everything a checkpoint holds, on the host.
#[derive(Clone, Debug, PartialEq)]
pub struct Checkpoint {
    /// Steps completed.
    pub step: u64,
    pub count: u32,
    pub sh_degree: u32,
    pub params: HostGroups,
    pub exp_avg: HostGroups,
    pub exp_avg_sq: HostGroups,
    pub poses: PoseRefiner,
    /// The run's length unit ([`super::init::scene_length`]); absent in checkpoints made before it.
    pub scene_length: Option<f32>,
    /// The live Gaussians' largest screen radii since the last refinement
    /// ([`TrainParams::download_screen_radii`]); absent in checkpoints made before them, which resume
    /// with none recorded.
    pub screen_radii: Option<Vec<u32>>,
    /// Wall time of the training up to this step, summed over the processes that trained it (absent in
    /// checkpoints made before it was kept, so a run resumed from one reports it as unknown).
    pub train_seconds: Option<f64>,
    /// Wall time of the run's cameras stage and initial Gaussians (absent as `train_seconds` is).
    pub cameras_seconds: Option<f64>,
}

impl Checkpoint {
    pub fn capture(
        ctx: &GpuContext,
        step: u64,
        params: &TrainParams,
        poses: &PoseRefiner,
        scene_length: f32,
    ) -> Checkpoint {
        let (exp_avg, exp_avg_sq) = params.download_moments(ctx);
        Checkpoint {
            step,
            count: params.count,
            sh_degree: params.sh_degree,
            params: params.download_params(ctx),
            exp_avg,
            exp_avg_sq,
            poses: poses.clone(),
            scene_length: Some(scene_length),
            screen_radii: Some(params.download_screen_radii(ctx)),
            train_seconds: None,
            cameras_seconds: None,
        }
    }

    /// Uploads the parameters into buffers of `capacity` rows.
    pub fn restore(&self, ctx: &GpuContext, capacity: u32) -> Result<TrainParams> {
        let params = TrainParams::from_host(
            ctx,
            self.sh_degree,
            self.count,
            capacity,
            &self.params,
            &self.exp_avg,
            &self.exp_avg_sq,
        )?;
        if let Some(radii) = &self.screen_radii {
            params.upload_screen_radii(ctx, radii)?;
        }
        Ok(params)
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let head = CheckpointHead {
            step: self.step,
            count: self.count,
            sh_degree: self.sh_degree,
            poses: &self.poses,
            scene_length: self.scene_length,
            screen_radii: self.screen_radii.as_deref(),
            train_seconds: self.train_seconds,
            cameras_seconds: self.cameras_seconds,
        };
        write(
            path,
            &head,
            Groups::Host([&self.params, &self.exp_avg, &self.exp_avg_sq]),
        )
    }

    pub fn load(path: &Path) -> Result<Checkpoint> {
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read checkpoint {}", path.display()))?;
        Self::parse(&bytes).with_context(|| format!("{} is not a valid nvs checkpoint", path.display()))
    }

    fn parse(bytes: &[u8]) -> Result<Checkpoint> {
        let (_, header) = safetensors::SafeTensors::read_metadata(bytes)?;
        let meta = header.metadata().as_ref().context("no metadata")?;
        let get = |key: &str| meta.get(key).with_context(|| format!("metadata lacks `{key}`"));
        if get("format")? != FORMAT {
            bail!("unknown format `{}` (expected {FORMAT})", get("format")?);
        }
        let step: u64 = get("step")?.parse().context("bad `step`")?;
        let count: u32 = get("count")?.parse().context("bad `count`")?;
        let sh_degree: u32 = get("sh_degree")?.parse().context("bad `sh_degree`")?;
        ensure!(sh_degree <= 3, "SH degree {sh_degree} is above 3");
        let scene_length = match meta.get("scene_length") {
            Some(text) => {
                let length: f32 = text.parse().context("bad `scene_length`")?;
                ensure!(
                    length.is_finite() && length > 0.0,
                    "`scene_length` {length} is not a positive length"
                );
                Some(length)
            }
            None => None,
        };
        let seconds = |key: &str| -> Result<Option<f64>> {
            let Some(text) = meta.get(key) else {
                return Ok(None);
            };
            let seconds: f64 = text.parse().with_context(|| format!("bad `{key}`"))?;
            ensure!(
                seconds.is_finite() && seconds >= 0.0,
                "`{key}` {seconds} is not a duration"
            );
            Ok(Some(seconds))
        };
        let (train_seconds, cameras_seconds) = (seconds("train_seconds")?, seconds("cameras_seconds")?);
        let tensors = safetensors::SafeTensors::deserialize(bytes)?;
        let pose_tensor = |name: &str, dtype: Dtype| -> Result<Vec<[u8; 8]>> {
            let t = tensors
                .tensor(name)
                .with_context(|| format!("missing tensor `{name}`"))?;
            ensure!(
                t.dtype() == dtype,
                "tensor `{name}` is {:?}, expected {dtype:?}",
                t.dtype()
            );
            Ok(t.data()
                .chunks_exact(8)
                .map(|c| c.try_into().expect("8 bytes"))
                .collect())
        };
        let rows = |name: &str| -> Result<Vec<Vec<f64>>> {
            let values: Vec<f64> = pose_tensor(name, Dtype::F64)?
                .into_iter()
                .map(f64::from_le_bytes)
                .collect();
            Ok(values.chunks_exact(9).map(|c| c.to_vec()).collect())
        };
        let steps: Vec<u64> = pose_tensor("pose.steps", Dtype::U64)?
            .into_iter()
            .map(u64::from_le_bytes)
            .collect();
        let residuals = rows("pose.residuals")?;
        let (m, v) = (rows("pose.exp_avg")?, rows("pose.exp_avg_sq")?);
        ensure!(
            residuals.len() == steps.len() && m.len() == steps.len() && v.len() == steps.len(),
            "the pose tensors disagree in camera count"
        );
        let poses = PoseRefiner {
            residuals: residuals
                .iter()
                .map(|r| r.as_slice().try_into().expect("9 values"))
                .collect(),
            adam: m
                .into_iter()
                .zip(v)
                .map(|(exp_avg, exp_avg_sq)| super::adam::CpuAdam { exp_avg, exp_avg_sq })
                .collect(),
            steps,
        };
        let mut sets: [HostGroups; 3] = std::array::from_fn(|_| std::array::from_fn(|_| Vec::new()));
        for (gi, &g) in GROUPS.iter().enumerate() {
            let stride = group_stride(g, sh_degree) as usize;
            for (si, prefix) in SETS.iter().enumerate() {
                let name = format!("{prefix}.{}", g.name());
                let t = tensors
                    .tensor(&name)
                    .with_context(|| format!("missing tensor `{name}`"))?;
                ensure!(
                    t.dtype() == Dtype::F32 && t.shape() == [count as usize, stride],
                    "tensor `{name}` is {:?} {:?}, expected F32 [{count}, {stride}]",
                    t.dtype(),
                    t.shape()
                );
                sets[si][gi] = t
                    .data()
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect();
            }
        }
        let [params, exp_avg, exp_avg_sq] = sets;
        let screen_radii = match tensors.tensor(RADII) {
            Ok(t) => {
                ensure!(
                    t.dtype() == Dtype::U32 && t.shape() == [count as usize],
                    "tensor `{RADII}` is {:?} {:?}, expected U32 [{count}]",
                    t.dtype(),
                    t.shape()
                );
                Some(
                    t.data()
                        .chunks_exact(4)
                        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                        .collect(),
                )
            }
            Err(safetensors::SafeTensorError::TensorNotFound(_)) => None,
            Err(e) => return Err(e.into()),
        };
        Ok(Checkpoint {
            step,
            count,
            sh_degree,
            params,
            exp_avg,
            exp_avg_sq,
            poses,
            scene_length,
            screen_radii,
            train_seconds,
            cameras_seconds,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checkpoint_round_trips_and_rejects_garbage() {
        let count = 3;
        let make = |scale: f32| -> HostGroups {
            std::array::from_fn(|gi| {
                (0..count * group_stride(GROUPS[gi], 3) as usize)
                    .map(|j| scale * (j as f32 + gi as f32 * 0.5))
                    .collect()
            })
        };
        let mut poses = PoseRefiner::new(2);
        poses.residuals[1][4] = 0.1 + 1e-17;
        poses.adam[1].exp_avg_sq[3] = 1.234_567_890_123_456_7e-9;
        poses.steps[1] = 7;
        let ck = Checkpoint {
            step: 42,
            count: count as u32,
            sh_degree: 3,
            params: make(1.0),
            exp_avg: make(0.1),
            exp_avg_sq: make(0.01),
            poses,
            scene_length: Some(7.843_2),
            screen_radii: Some(vec![0, 17, u32::MAX]),
            train_seconds: Some(12_345.678_901_234_5),
            cameras_seconds: Some(0.1 + 0.2),
        };
        let dir = std::env::temp_dir().join(format!("nvs-ckpt-{}", std::process::id()));
        let path = dir.join("checkpoint.safetensors");
        ck.save(&path).unwrap();
        assert_eq!(Checkpoint::load(&path).unwrap(), ck);
        // The streamed file is what the crate serialises from the same tensors: the same header (up to
        // the order of the metadata's keys, a HashMap's) and the same data, in the same place.
        let bytes = std::fs::read(&path).unwrap();
        let parsed = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let (n, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let again = safetensors::serialize(parsed.tensors(), header.metadata().clone()).unwrap();
        let (n_again, header_again) = safetensors::SafeTensors::read_metadata(&again).unwrap();
        assert_eq!(n, n_again);
        assert_eq!(header.metadata(), header_again.metadata());
        let infos = |h: &Metadata| {
            let mut infos: Vec<(String, String)> = h
                .tensors()
                .into_iter()
                .map(|(name, info)| (name, format!("{info:?}")))
                .collect();
            infos.sort();
            infos
        };
        assert_eq!(infos(&header), infos(&header_again));
        assert!(bytes[n..] == again[n..], "the streamed tensor data differs");
        // Checkpoints made before the radii and the times were kept still load, with none recorded.
        let without = Checkpoint {
            screen_radii: None,
            train_seconds: None,
            cameras_seconds: None,
            ..ck.clone()
        };
        without.save(&path).unwrap();
        assert_eq!(Checkpoint::load(&path).unwrap(), without);
        std::fs::write(&path, b"not a checkpoint").unwrap();
        let err = format!("{:#}", Checkpoint::load(&path).unwrap_err());
        assert!(err.contains("checkpoint.safetensors"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
