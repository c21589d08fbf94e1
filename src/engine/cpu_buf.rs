//! Device buffers of the CPU backend: shared, reference-counted f32 storage with word views, the
//! same model as a wgpu buffer. A kernel call borrows its inputs read-only and its outputs
//! writable; [`CpuBuf::borrow_set`] checks that no writable view overlaps any other view of the
//! same call (the rule wgpu enforces for bindings), which is what makes the borrows sound.

use std::cell::{Cell, UnsafeCell};
use std::rc::Rc;

use super::DeviceMemory;

/// A view of `len` 32-bit words at word offset `off` in shared storage. u32 data (indices,
/// counts, actions) lives in the same storage, reinterpreted with `bytemuck`.
#[derive(Clone)]
pub struct CpuBuf {
    data: Rc<Storage>,
    off: usize,
    len: usize,
}

impl std::fmt::Debug for CpuBuf {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "CpuBuf(off {}, len {})", self.off, self.len)
    }
}

/// 16 words on a 64-byte boundary, the unit of the storage: every buffer starts on a cache line,
/// so the rows of a matrix with a multiple of 16 columns do too (the AMX tile loads and stores run
/// ≈ 2.5 times slower on rows that straddle two lines; see `cpu::amx`).
#[repr(C, align(64))]
struct Line([UnsafeCell<u32>; 16]);

thread_local! {
    /// The CPU backend's buffers live on the thread that made them (`Rc`), so each thread meters
    /// its own (and tests running side by side do not see each other's).
    static METER: Cell<DeviceMemory> = const { Cell::new(DeviceMemory { live: 0, peak: 0 }) };
}

/// This thread's CPU buffers (see [`DeviceMemory`]).
pub(crate) fn device_memory() -> DeviceMemory {
    METER.get()
}

/// Start this thread's peak over from what is alive now.
pub(crate) fn reset_device_peak() {
    meter(DeviceMemory::reset_peak);
}

fn meter(f: impl FnOnce(&mut DeviceMemory)) {
    METER.with(|m| {
        let mut v = m.get();
        f(&mut v);
        m.set(v);
    });
}

/// One allocation's lines, metered from creation to drop.
struct Storage(Box<[Line]>);

impl Storage {
    fn bytes(&self) -> u64 {
        std::mem::size_of_val::<[Line]>(&self.0) as u64
    }
}

impl Drop for Storage {
    fn drop(&mut self) {
        let bytes = self.bytes();
        meter(|m| m.shrink(bytes));
    }
}

/// `len` words, word i = `word(i)` (the padding of the last line 0).
fn storage(len: usize, word: impl Fn(usize) -> u32) -> Rc<Storage> {
    let s = Storage(
        (0..len.div_ceil(16))
            .map(|l| {
                Line(std::array::from_fn(|i| {
                    let w = l * 16 + i;
                    UnsafeCell::new(if w < len { word(w) } else { 0 })
                }))
            })
            .collect(),
    );
    let bytes = s.bytes();
    meter(|m| m.grow(bytes));
    Rc::new(s)
}

impl CpuBuf {
    pub fn zeros(len: usize) -> Self {
        CpuBuf {
            data: storage(len, |_| 0),
            off: 0,
            len,
        }
    }

    pub fn from_f32(v: &[f32]) -> Self {
        CpuBuf {
            data: storage(v.len(), |i| v[i].to_bits()),
            off: 0,
            len: v.len(),
        }
    }

    /// Words are stored as raw bits, so u32 data (and any NaN payload) round-trips exactly.
    pub fn from_u32(v: &[u32]) -> Self {
        CpuBuf {
            data: storage(v.len(), |i| v[i]),
            off: 0,
            len: v.len(),
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// A sub-view of `len` words starting `off` words in.
    pub fn slice(&self, off: usize, len: usize) -> CpuBuf {
        assert!(
            off + len <= self.len,
            "CpuBuf::slice {off}+{len} past the end ({})",
            self.len
        );
        CpuBuf {
            data: self.data.clone(),
            off: self.off + off,
            len,
        }
    }

    /// Pointer to the first word of the view. Writing through it is allowed (UnsafeCell).
    fn ptr(&self) -> *mut f32 {
        // SAFETY: off ≤ storage length (checked by `slice`), so the offset stays in bounds; the
        // lines are plain words (repr(C), no padding between them).
        unsafe { (self.data.0.as_ptr() as *mut f32).add(self.off) }
    }

    fn overlaps(&self, o: &CpuBuf) -> bool {
        Rc::ptr_eq(&self.data, &o.data) && self.off < o.off + o.len && o.off < self.off + self.len
    }

    /// Copy out as f32.
    pub fn to_f32(&self) -> Vec<f32> {
        Self::borrow_set(&[self], &[], |r, _| r[0].to_vec())
    }

    /// Copy out as u32.
    pub fn to_u32(&self) -> Vec<u32> {
        Self::borrow_set(&[self], &[], |r, _| {
            bytemuck::cast_slice::<f32, u32>(r[0]).to_vec()
        })
    }

    /// Borrow as u32 words (indices, counts) for the duration of `f`.
    pub fn with_u32<R>(&self, f: impl FnOnce(&[u32]) -> R) -> R {
        Self::borrow_set(&[self], &[], |r, _| {
            f(bytemuck::cast_slice::<f32, u32>(r[0]))
        })
    }

    /// Overwrite with host data of the same length.
    pub fn write_f32(&self, v: &[f32]) {
        assert_eq!(
            v.len(),
            self.len,
            "write: {} words into a view of {}",
            v.len(),
            self.len
        );
        Self::borrow_set(&[], &[self], |_, w| w[0].copy_from_slice(v));
    }

    /// Borrow `reads` as `&[f32]` and `writes` as `&mut [f32]` for the duration of `f`, after
    /// checking that every writable view is disjoint from every other view in the call.
    pub fn borrow_set<R>(
        reads: &[&CpuBuf],
        writes: &[&CpuBuf],
        f: impl FnOnce(&[&[f32]], &mut [&mut [f32]]) -> R,
    ) -> R {
        for (i, w) in writes.iter().enumerate() {
            for (j, o) in writes.iter().enumerate() {
                assert!(
                    i == j || !w.overlaps(o),
                    "CPU kernel: writable views {i} and {j} overlap"
                );
            }
            for (j, o) in reads.iter().enumerate() {
                assert!(
                    !w.overlaps(o),
                    "CPU kernel: writable view {i} overlaps input {j}"
                );
            }
        }
        // SAFETY: the views are in bounds (checked at construction) and no writable view overlaps
        // any other view, so the shared and exclusive slices never alias. The backend is !Sync
        // (Rc), and borrows end with `f`.
        unsafe {
            let r: Vec<&[f32]> = reads
                .iter()
                .map(|b| std::slice::from_raw_parts(b.ptr(), b.len))
                .collect();
            let mut w: Vec<&mut [f32]> = writes
                .iter()
                .map(|b| std::slice::from_raw_parts_mut(b.ptr(), b.len))
                .collect();
            f(&r, &mut w)
        }
    }
}
