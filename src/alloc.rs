//! The global allocator: the system's, with every allocation of at least [`WIDE`] bytes started on a
//! cache line.
//!
//! oneDNN's convolutions load and store whole 64-byte lines; on the 16-byte boundary of glibc's
//! allocations every line of a buffer straddled two, and a bf16 step's convolutions took 1.7 times
//! as long (docs/NOTES.md, "Kernel choices"). Feature maps handed from one layer's convolution to the
//! next in oneDNN's own layout ([`crate::model::onednn::Link`]) are candle tensors, whose storage is
//! a plain `Vec`, so the alignment has to come from the allocator itself.

use std::alloc::{GlobalAlloc, Layout, System};

/// Allocations from this size up are 64-byte aligned; smaller ones keep the system's alignment
/// (padding every small allocation to a line would waste more than it saves).
pub const WIDE: usize = 4096;
const LINE: usize = 64;

/// The system allocator with large blocks on cache lines.
pub struct CacheLines;

/// The layout a block of `layout` is allocated and freed with: the same for both, since it
/// depends on the size and the requested alignment only.
fn widened(layout: Layout) -> Layout {
    if layout.size() >= WIDE && layout.align() < LINE {
        // A power of two larger than the old alignment; the size is unchanged and non-zero.
        Layout::from_size_align(layout.size(), LINE).expect("a valid layout")
    } else {
        layout
    }
}

// SAFETY: every call forwards to `System` with the layout `widened` gives, which is a valid layout
// at least as aligned as the caller's, and a block is freed with the same layout it was allocated
// with (`widened` is a function of the layout alone). `realloc` keeps that rule where a block
// crosses `WIDE` by allocating, copying and freeing.
unsafe impl GlobalAlloc for CacheLines {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: the caller's layout has a non-zero size, and so has the widened one.
        unsafe { System.alloc(widened(layout)) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        // SAFETY: as in `alloc`.
        unsafe { System.alloc_zeroed(widened(layout)) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` was allocated by this allocator with `layout`, so by System with the
        // widened layout.
        unsafe { System.dealloc(ptr, widened(layout)) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: the caller guarantees `new_size`, rounded up to the alignment, does not
        // overflow isize, and the alignment is a valid one.
        let new = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        let (old_wide, new_wide) = (widened(layout), widened(new));
        if old_wide.align() == new_wide.align() {
            // SAFETY: allocated by System with `old_wide`; the new block keeps its alignment.
            return unsafe { System.realloc(ptr, old_wide, new_size) };
        }
        // SAFETY: `new` has a non-zero size (the caller's contract).
        let moved = unsafe { self.alloc(new) };
        if !moved.is_null() {
            // SAFETY: both blocks are live, distinct and at least this long.
            unsafe {
                std::ptr::copy_nonoverlapping(ptr, moved, layout.size().min(new_size));
                self.dealloc(ptr, layout);
            }
        }
        moved
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn large_vectors_start_on_a_cache_line_and_survive_growth_across_the_bound() {
        for len in [WIDE / 4, WIDE, 3 * WIDE + 4, 1 << 20] {
            let v = vec![1f32; len];
            assert_eq!(v.as_ptr() as usize % LINE, 0, "{len} floats");
        }
        // Growing from below the bound to above it moves the block onto a line and keeps the data.
        let mut v: Vec<u8> = (0..100u8).collect();
        v.reserve_exact(2 * WIDE);
        assert_eq!(v.as_ptr() as usize % LINE, 0);
        assert!(v.iter().copied().eq(0..100u8));
        // And back below it.
        v.truncate(10);
        v.shrink_to_fit();
        assert!(v.iter().copied().eq(0..10u8));
        let zeroed = vec![0u64; WIDE];
        assert_eq!(zeroed.as_ptr() as usize % LINE, 0);
        assert!(zeroed.iter().all(|&x| x == 0));
    }
}
