//! Zeroed, 64-byte aligned buffers: a packed weight panel or an activation row then starts on a
//! cache line, so a 512-bit load never straddles two lines and two threads writing neighbouring
//! 16-lane panels never share one.
use std::alloc::{self, Layout};
use std::ptr::NonNull;

/// Cache-line alignment.
pub(crate) const ALIGN: usize = 64;

/// A fixed-length, zero-initialised, 64-byte aligned array of plain numbers.
pub(crate) struct AlignedVec<T: Copy> {
    ptr: NonNull<T>,
    len: usize,
}

// SAFETY: AlignedVec owns its allocation like a Vec<T>; T is a plain number type.
unsafe impl<T: Copy + Send> Send for AlignedVec<T> {}
// SAFETY: shared references only read (see `as_ptr`); writers go through `&mut`.
unsafe impl<T: Copy + Sync> Sync for AlignedVec<T> {}

impl<T: Copy> AlignedVec<T> {
    fn layout(len: usize) -> Layout {
        let bytes = (len * std::mem::size_of::<T>()).max(ALIGN);
        // A valid layout: ALIGN is a power of two and `bytes` cannot overflow isize for the
        // sizes a network plan asks for (checked by `Layout::from_size_align`).
        Layout::from_size_align(bytes.next_multiple_of(ALIGN), ALIGN)
            .unwrap_or_else(|_| alloc::handle_alloc_error(Layout::new::<T>()))
    }

    /// `len` zeros (all-zero bits is 0 for every number type used here).
    pub(crate) fn zeroed(len: usize) -> Self {
        let layout = Self::layout(len);
        // SAFETY: the layout has a non-zero size.
        let raw = unsafe { alloc::alloc_zeroed(layout) } as *mut T;
        let ptr = NonNull::new(raw).unwrap_or_else(|| alloc::handle_alloc_error(layout));
        Self { ptr, len }
    }

    /// A copy of `values`.
    #[allow(dead_code)]
    pub(crate) fn from_slice(values: &[T]) -> Self {
        let mut v = Self::zeroed(values.len());
        v.as_mut_slice().copy_from_slice(values);
        v
    }

    pub(crate) fn len(&self) -> usize {
        self.len
    }

    pub(crate) fn as_slice(&self) -> &[T] {
        // SAFETY: `len` initialised elements live at `ptr`.
        unsafe { std::slice::from_raw_parts(self.ptr.as_ptr(), self.len) }
    }

    pub(crate) fn as_mut_slice(&mut self) -> &mut [T] {
        // SAFETY: as above, and `&mut self` makes the access unique.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.as_ptr(), self.len) }
    }

    pub(crate) fn as_ptr(&self) -> *const T {
        self.ptr.as_ptr()
    }

    pub(crate) fn as_mut_ptr(&mut self) -> *mut T {
        self.ptr.as_ptr()
    }
}

impl<T: Copy> Drop for AlignedVec<T> {
    fn drop(&mut self) {
        // SAFETY: allocated in `zeroed` with this very layout.
        unsafe { alloc::dealloc(self.ptr.as_ptr() as *mut u8, Self::layout(self.len)) }
    }
}

impl<T: Copy + std::fmt::Debug> std::fmt::Debug for AlignedVec<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "AlignedVec(len {})", self.len)
    }
}
