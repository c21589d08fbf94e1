//! Checkpoints as safetensors (DESIGN §8): every tensor of a flat parameter buffer under its
//! layout name (PyTorch conventions, weight [out, in], so `safetensors` + `torch.nn` rebuild the
//! actor in a few lines), target networks under `target.*`, Adam moments under
//! `optim.exp_avg.*` / `optim.exp_avg_sq.*`, and in the metadata the resolved config (`config`,
//! JSON) and the training counters (`state`, JSON). Files are written atomically: to
//! `NAME.tmp` in the same folder, synced, then renamed over `NAME`, so a crash never leaves a
//! half-written checkpoint where the last good one was.

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;

use crate::engine::ParamLayout;

/// Tensors and metadata on the host, ready to write (or just read).
#[derive(Clone, Default)]
pub struct Checkpoint {
    /// name → (shape, data).
    pub tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
    pub metadata: HashMap<String, String>,
}

impl Checkpoint {
    /// Add every tensor of `flat` (laid out by `layout`) as `{prefix}{name}`.
    pub fn add_flat(&mut self, prefix: &str, layout: &ParamLayout, flat: &[f32]) {
        assert!(
            flat.len() >= layout.total(),
            "checkpoint: flat buffer shorter than its layout"
        );
        for e in layout.entries() {
            self.tensors.push((
                format!("{prefix}{}", e.name),
                e.shape.clone(),
                flat[e.offset..e.offset + e.len].to_vec(),
            ));
        }
    }

    /// Fill `flat` (laid out by `layout`) from the tensors named `{prefix}{name}`; an error names
    /// `file` and the missing or misshapen tensor.
    pub fn read_flat(&self, prefix: &str, layout: &ParamLayout, file: &str) -> Result<Vec<f32>> {
        let mut flat = vec![0.0f32; layout.total()];
        for e in layout.entries() {
            let name = format!("{prefix}{}", e.name);
            let Some((_, shape, data)) = self.tensors.iter().find(|(n, _, _)| *n == name) else {
                bail!(
                    "{file}: no tensor `{name}` (was it written by another method or model size?)"
                );
            };
            ensure!(
                *shape == e.shape,
                "{file}: tensor `{name}` has shape {shape:?}, this model expects {:?} \
                 (check [model] hidden and the env in the config)",
                e.shape
            );
            flat[e.offset..e.offset + e.len].copy_from_slice(data);
        }
        Ok(flat)
    }

    /// Serialise and write atomically to `path`.
    pub fn write_atomic(&self, path: &Path) -> Result<()> {
        let mut order: Vec<usize> = (0..self.tensors.len()).collect();
        order.sort_by(|&a, &b| self.tensors[a].0.cmp(&self.tensors[b].0));
        let views: Vec<(String, TensorView)> = order
            .iter()
            .map(|&i| {
                let (name, shape, data) = &self.tensors[i];
                let view = TensorView::new(Dtype::F32, shape.clone(), bytemuck::cast_slice(data))
                    .expect("shape matches data");
                (name.clone(), view)
            })
            .collect();
        let bytes = safetensors::serialize(views, Some(self.metadata.clone()))
            .with_context(|| format!("serialising checkpoint {}", path.display()))?;
        write_file_atomic(path, &bytes)
    }

    /// Read a checkpoint (f32 tensors only) with its metadata.
    pub fn read(path: &Path) -> Result<Checkpoint> {
        let bytes = std::fs::read(path)
            .with_context(|| format!("reading checkpoint {}", path.display()))?;
        // Checkpoints are written whole (temp file, fsync, rename), so a file that does not
        // parse was cut short or changed by something else.
        let damaged = |e: safetensors::SafeTensorError| {
            anyhow::anyhow!(
                "{}: not a complete safetensors file ({e:?}, {} bytes): it is truncated or \
                 damaged; restore it from a copy, or train the run again",
                path.display(),
                bytes.len()
            )
        };
        let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(damaged)?;
        let st = SafeTensors::deserialize(&bytes).map_err(damaged)?;
        let mut ck = Checkpoint {
            metadata: meta.metadata().clone().unwrap_or_default(),
            ..Default::default()
        };
        for (name, t) in st.tensors() {
            ensure!(
                t.dtype() == Dtype::F32,
                "{}: tensor `{name}` is {:?}; checkpoints hold F32 tensors",
                path.display(),
                t.dtype()
            );
            let data: Vec<f32> = t
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            ck.tensors.push((name, t.shape().to_vec(), data));
        }
        Ok(ck)
    }
}

/// Write `bytes` to `path` atomically (temp file in the same folder, fsync, rename).
pub fn write_file_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_stream_atomic(path, |f| Ok(f.write_all(bytes)?))
}

/// Write `path` atomically from `fill`, which writes the contents into the temp file (so a big
/// file need not be built in memory first).
pub fn write_stream_atomic(
    path: &Path,
    fill: impl FnOnce(&mut std::fs::File) -> Result<()>,
) -> Result<()> {
    let tmp = path.with_extension(match path.extension() {
        Some(e) => format!("{}.tmp", e.to_string_lossy()),
        None => "tmp".into(),
    });
    let written = (|| {
        let mut f =
            std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        fill(&mut f).with_context(|| format!("writing {}", tmp.display()))?;
        f.sync_all()
            .with_context(|| format!("syncing {}", tmp.display()))?;
        std::fs::rename(&tmp, path)
            .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
    })();
    if written.is_err() {
        // The target is as it was; the half-written temp file is of no use to anyone.
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_errors() {
        let mut l = ParamLayout::new();
        l.add("m.a.weight", &[3, 2]);
        l.add("m.a.bias", &[3]);
        let flat: Vec<f32> = (0..l.total()).map(|i| i as f32 * 0.5).collect();
        let mut ck = Checkpoint::default();
        ck.add_flat("", &l, &flat);
        ck.metadata.insert("config".into(), "{}".into());
        let dir = std::env::temp_dir().join(format!("ac2c-ck-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("x.safetensors");
        ck.write_atomic(&p).unwrap();
        assert!(!dir.join("x.safetensors.tmp").exists());
        let back = Checkpoint::read(&p).unwrap();
        assert_eq!(back.metadata.get("config").map(String::as_str), Some("{}"));
        let got = back.read_flat("", &l, "x").unwrap();
        for e in l.entries() {
            assert_eq!(
                got[e.offset..e.offset + e.len],
                flat[e.offset..e.offset + e.len]
            );
        }
        let mut l2 = ParamLayout::new();
        l2.add("m.a.weight", &[2, 3]);
        let err = back.read_flat("", &l2, "x").unwrap_err().to_string();
        assert!(
            err.contains("m.a.weight") && err.contains("[3, 2]"),
            "{err}"
        );
        let err = back.read_flat("target.", &l, "x").unwrap_err().to_string();
        assert!(err.contains("target.m.a.weight"), "{err}");
        // Cut short, or junk: the error names the file and says it is damaged.
        let whole = std::fs::read(&p).unwrap();
        for bad in [
            &whole[..whole.len() - 3],
            &whole[..5],
            b"not a checkpoint".as_slice(),
        ] {
            let q = dir.join("bad.safetensors");
            std::fs::write(&q, bad).unwrap();
            let err = match Checkpoint::read(&q) {
                Ok(_) => panic!("{} bytes read as a checkpoint", bad.len()),
                Err(e) => e.to_string(),
            };
            assert!(
                err.contains("bad.safetensors") && err.contains("truncated or damaged"),
                "{err}"
            );
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    /// A write that fails (here the rename, onto a folder) leaves the target as it was and no
    /// temp file behind.
    #[test]
    fn a_failed_atomic_write_leaves_no_temp_file() {
        let dir = std::env::temp_dir().join(format!("ac2c-ck-fail-{}", std::process::id()));
        let target = dir.join("out.safetensors");
        std::fs::create_dir_all(target.join("inside")).unwrap();
        let err = write_file_atomic(&target, b"bytes").unwrap_err();
        assert!(format!("{err:#}").contains("renaming"), "{err:#}");
        assert!(target.join("inside").is_dir(), "the folder was kept");
        assert!(!dir.join("out.safetensors.tmp").exists(), "temp file left");
        let err = write_stream_atomic(&dir.join("x.bin"), |_| anyhow::bail!("no")).unwrap_err();
        assert!(format!("{err:#}").contains("writing"), "{err:#}");
        assert!(!dir.join("x.bin.tmp").exists() && !dir.join("x.bin").exists());
        std::fs::remove_dir_all(&dir).ok();
    }
}
