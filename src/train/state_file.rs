//! Safetensors files too big to build in memory (DDPG's replay buffer, 1.4 GB at the paper's
//! sizes): tensors of 32-bit words (F32 or U32, bit-exact), written from host slices or streamed
//! from device views through a bounded host buffer, read back into device views the same way. The
//! header is the safetensors library's own ([`Metadata`]), so any safetensors reader opens the
//! files. Files are written atomically (`NAME.tmp`, fsync, rename), like checkpoints.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use safetensors::tensor::{Metadata, TensorInfo};
use safetensors::Dtype;

use crate::engine::Backend;
use crate::env::batch::WordType;
use crate::train::checkpoint::write_stream_atomic;

/// Words per read-back or upload (16 MiB): the most host memory a device tensor costs at once.
const CHUNK: usize = 1 << 22;

fn dtype_of(t: WordType) -> Dtype {
    match t {
        WordType::F32 => Dtype::F32,
        WordType::U32 => Dtype::U32,
    }
}

/// Where the words of a tensor to write come from.
pub enum Words<'a, B: Backend> {
    Host(&'a [u32]),
    /// A device view, read back `CHUNK` words at a time.
    Device(B::Buf),
}

/// One tensor of a file to write.
pub struct Tensor<'a, B: Backend> {
    pub name: String,
    pub dtype: WordType,
    pub shape: Vec<usize>,
    pub words: Words<'a, B>,
}

impl<'a, B: Backend> Tensor<'a, B> {
    pub fn host(name: &str, dtype: WordType, shape: &[usize], words: &'a [u32]) -> Self {
        Tensor {
            name: name.into(),
            dtype,
            shape: shape.to_vec(),
            words: Words::Host(words),
        }
    }

    /// The first `shape.product()` words of `buf`.
    pub fn device(be: &B, name: &str, dtype: WordType, shape: &[usize], buf: &B::Buf) -> Self {
        let n = shape.iter().product();
        Tensor {
            name: name.into(),
            dtype,
            shape: shape.to_vec(),
            words: Words::Device(be.slice(buf, 0, n)),
        }
    }

    fn len(&self) -> usize {
        self.shape.iter().product()
    }
}

/// Write `tensors` (in this order) and `metadata` to `path` atomically; returns the file size.
pub fn write<B: Backend>(
    be: &B,
    path: &Path,
    tensors: &[Tensor<'_, B>],
    metadata: HashMap<String, String>,
) -> Result<u64> {
    let mut infos = Vec::with_capacity(tensors.len());
    let mut off = 0usize;
    for t in tensors {
        if let Words::Host(w) = &t.words {
            assert_eq!(w.len(), t.len(), "{}: shape vs words", t.name);
        }
        let end = off + 4 * t.len();
        infos.push((
            t.name.clone(),
            TensorInfo {
                dtype: dtype_of(t.dtype),
                shape: t.shape.clone(),
                data_offsets: (off, end),
            },
        ));
        off = end;
    }
    let meta = Metadata::new(Some(metadata), infos)
        .map_err(|e| anyhow::anyhow!("{}: bad tensor list: {e:?}", path.display()))?;
    let mut header = serde_json::to_vec(&meta)?;
    // The safetensors library pads the header to 8 bytes with spaces; so do we.
    header.resize(header.len().next_multiple_of(8), b' ');
    write_stream_atomic(path, |f| {
        let mut w = BufWriter::with_capacity(1 << 20, f);
        w.write_all(&(header.len() as u64).to_le_bytes())?;
        w.write_all(&header)?;
        for t in tensors {
            match &t.words {
                Words::Host(words) => w.write_all(bytemuck::cast_slice(words))?,
                Words::Device(buf) => {
                    let n = t.len();
                    for start in (0..n).step_by(CHUNK) {
                        let len = CHUNK.min(n - start);
                        let words = be.read_u32(&be.slice(buf, start, len));
                        w.write_all(bytemuck::cast_slice(&words))?;
                    }
                }
            }
        }
        w.flush()?;
        Ok(())
    })?;
    Ok((8 + header.len() + off) as u64)
}

/// A file written by [`write`] (or any safetensors file of 32-bit tensors), open for reading
/// tensor by tensor.
pub struct StateFile {
    path: PathBuf,
    file: File,
    /// Byte offset of the data section.
    data: u64,
    tensors: HashMap<String, TensorInfo>,
    pub metadata: HashMap<String, String>,
}

impl StateFile {
    /// Open `path` and check its header (reads the header only).
    pub fn open(path: &Path) -> Result<StateFile> {
        let p = path.display();
        let mut file = File::open(path).with_context(|| format!("opening {p}"))?;
        let size = file
            .metadata()
            .with_context(|| format!("reading {p}"))?
            .len();
        let mut n = [0u8; 8];
        file.read_exact(&mut n)
            .with_context(|| format!("{p}: not a safetensors file (shorter than 8 bytes)"))?;
        let n = u64::from_le_bytes(n);
        ensure!(
            n <= 100_000_000 && 8 + n <= size,
            "{p}: not a safetensors file (header of {n} bytes in a file of {size})"
        );
        let mut header = vec![0u8; n as usize];
        file.read_exact(&mut header)
            .with_context(|| format!("reading {p}"))?;
        let meta: Metadata = serde_json::from_slice(&header)
            .map_err(|e| anyhow::anyhow!("{p}: not a safetensors header: {e}"))?;
        let end = meta
            .tensors()
            .values()
            .map(|t| t.data_offsets.1 as u64)
            .max()
            .unwrap_or(0);
        ensure!(
            8 + n + end == size,
            "{p}: the file is {size} bytes, its header describes {} (a truncated or partly \
             written file?)",
            8 + n + end
        );
        Ok(StateFile {
            path: path.to_path_buf(),
            file,
            data: 8 + n,
            tensors: meta
                .tensors()
                .into_iter()
                .map(|(k, v)| (k, v.clone()))
                .collect(),
            metadata: meta.metadata().clone().unwrap_or_default(),
        })
    }

    /// Tensor names, sorted.
    pub fn names(&self) -> Vec<&str> {
        let mut v: Vec<&str> = self.tensors.keys().map(String::as_str).collect();
        v.sort_unstable();
        v
    }

    /// (word type, shape) of tensor `name`, if it is one of 32-bit words.
    pub fn info(&self, name: &str) -> Option<(WordType, Vec<usize>)> {
        let t = self.tensors.get(name)?;
        let dtype = match t.dtype {
            Dtype::F32 => WordType::F32,
            Dtype::U32 => WordType::U32,
            _ => return None,
        };
        Some((dtype, t.shape.clone()))
    }

    /// The metadata value `key`, or an error naming the file.
    pub fn meta(&self, key: &str) -> Result<&str> {
        self.metadata
            .get(key)
            .map(String::as_str)
            .with_context(|| format!("{}: no `{key}` metadata", self.path.display()))
    }

    /// Byte range of `name` after checking its dtype and shape.
    fn locate(&self, name: &str, dtype: WordType, shape: &[usize]) -> Result<(u64, usize)> {
        let p = self.path.display();
        let Some(t) = self.tensors.get(name) else {
            bail!("{p}: no tensor `{name}` (was the file written by another kind of run?)");
        };
        ensure!(
            t.dtype == dtype_of(dtype) && t.shape == shape,
            "{p}: tensor `{name}` is {:?} {:?}, this run needs {:?} {shape:?} (were the run's \
             config or --envs changed since the file was written?)",
            t.dtype,
            t.shape,
            dtype_of(dtype)
        );
        Ok((
            self.data + t.data_offsets.0 as u64,
            shape.iter().product::<usize>(),
        ))
    }

    fn read_words(&mut self, at: u64, n: usize) -> Result<Vec<u32>> {
        let mut bytes = vec![0u8; 4 * n];
        self.file.seek(SeekFrom::Start(at))?;
        self.file
            .read_exact(&mut bytes)
            .with_context(|| format!("reading {}", self.path.display()))?;
        Ok(bytes
            .chunks_exact(4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect())
    }

    /// The words of tensor `name` on the host, checked to be `dtype` of `shape`.
    pub fn read_host(&mut self, name: &str, dtype: WordType, shape: &[usize]) -> Result<Vec<u32>> {
        let (at, n) = self.locate(name, dtype, shape)?;
        self.read_words(at, n)
    }

    /// Fill the first `shape.product()` words of `dst` with tensor `name` (checked to be `dtype`
    /// of `shape`), `CHUNK` words at a time.
    pub fn read_into<B: Backend>(
        &mut self,
        be: &B,
        name: &str,
        dtype: WordType,
        shape: &[usize],
        dst: &B::Buf,
    ) -> Result<()> {
        let (at, n) = self.locate(name, dtype, shape)?;
        for start in (0..n).step_by(CHUNK) {
            let len = CHUNK.min(n - start);
            let words = self.read_words(at + 4 * start as u64, len)?;
            // Through a fresh buffer and a recorded copy, submitted per chunk: a queued write
            // would hold every chunk in staging memory until the next submit.
            let chunk = be.upload_u32(&words, "state file chunk");
            be.copy(&chunk, &be.slice(dst, start, len));
            be.submit();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::CpuBackend;

    #[test]
    fn round_trip_through_chunks_and_the_safetensors_reader() {
        let be = CpuBackend::new();
        // A device tensor longer than one chunk (the last chunk partial), NaN payloads and
        // u32 words included: every word comes back bit-exact.
        let n = CHUNK + 3;
        let big: Vec<u32> = (0..n as u32)
            .map(|i| i.wrapping_mul(2_654_435_761))
            .collect();
        let buf = be.upload_u32(&big, "big");
        let small = [f32::NAN.to_bits() | 7, 1.5f32.to_bits(), u32::MAX];
        let dir = std::env::temp_dir().join(format!("ac2c-state-file-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("s.safetensors");
        let meta = HashMap::from([("stamp".to_string(), "{\"updates\":3}".to_string())]);
        let ts = [
            Tensor::device(&be, "a.big", WordType::U32, &[n], &buf),
            Tensor::host("b.small", WordType::F32, &[3], &small),
        ];
        let size = write(&be, &path, &ts, meta).unwrap();
        assert_eq!(std::fs::metadata(&path).unwrap().len(), size);
        assert!(!dir.join("s.safetensors.tmp").exists());

        // The safetensors library reads it.
        let bytes = std::fs::read(&path).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        assert_eq!(st.tensor("b.small").unwrap().dtype(), Dtype::F32);
        assert_eq!(st.tensor("a.big").unwrap().shape(), &[n]);

        let mut f = StateFile::open(&path).unwrap();
        assert_eq!(f.names(), vec!["a.big", "b.small"]);
        assert_eq!(f.meta("stamp").unwrap(), "{\"updates\":3}");
        assert_eq!(f.info("b.small"), Some((WordType::F32, vec![3])));
        assert_eq!(f.read_host("b.small", WordType::F32, &[3]).unwrap(), small);
        let back = be.zeros(n + 5, "back");
        f.read_into(&be, "a.big", WordType::U32, &[n], &back)
            .unwrap();
        let got = be.read_u32(&back);
        assert!(got[..n] == big[..], "device round trip");
        assert_eq!(got[n..], [0; 5], "past the tensor untouched");

        // Errors name the file, the tensor and what was expected.
        let e = f.read_host("b.small", WordType::U32, &[3]).unwrap_err();
        assert!(format!("{e}").contains("b.small") && format!("{e}").contains("U32"));
        let e = f.read_host("c", WordType::F32, &[1]).unwrap_err();
        assert!(format!("{e}").contains("no tensor `c`"), "{e}");
        std::fs::write(&path, &bytes[..bytes.len() - 4]).unwrap();
        let e = StateFile::open(&path).err().unwrap();
        assert!(format!("{e}").contains("truncated"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
