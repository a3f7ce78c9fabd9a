//! Large output buffers that are cheap to fault in: a private anonymous mapping advised for
//! transparent huge pages. A batch's ~400 MB of float outputs touched for the first time costs a
//! page fault per 4 KiB (measured on the 2-core VM: 305 ms per 256 MiB); in 2 MiB pages, where
//! the kernel allows them (`transparent_hugepage/enabled` = madvise or always), 85 ms.

use crate::error::{FnavError, Result};

pub struct PageBuffer {
    ptr: *mut u8,
    len: usize,
}

// SAFETY: the mapping is owned by this value alone (unmapped once, in Drop) and is not tied to a
// thread.
unsafe impl Send for PageBuffer {}
// SAFETY: &self gives no access to the bytes, only their address; whoever writes through it
// must own the buffer exclusively (see the binding's exclusive output memory).
unsafe impl Sync for PageBuffer {}

impl PageBuffer {
    /// `len` zeroed bytes (at least one page is mapped), page-aligned.
    pub fn new(len: usize) -> Result<PageBuffer> {
        let map_len = len.max(1);
        // SAFETY: a fresh anonymous mapping; no existing memory is affected.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                map_len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
                -1,
                0,
            )
        };
        if ptr == libc::MAP_FAILED {
            return Err(FnavError::resource(format!("cannot allocate {len} bytes of output memory")));
        }
        // Advice only: without huge pages the buffer works the same, in 4 KiB pages.
        // SAFETY: the range is the mapping just made.
        unsafe { libc::madvise(ptr, map_len, libc::MADV_HUGEPAGE) };
        Ok(PageBuffer { ptr: ptr as *mut u8, len })
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn as_mut_ptr(&self) -> *mut u8 {
        self.ptr
    }
}

impl Drop for PageBuffer {
    fn drop(&mut self) {
        // SAFETY: unmaps exactly the mapping `new` made, once.
        unsafe { libc::munmap(self.ptr as *mut libc::c_void, self.len.max(1)) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buffers_are_zeroed_page_aligned_and_writable() {
        for len in [0, 1, 4096, 5 << 20] {
            let b = PageBuffer::new(len).unwrap();
            assert_eq!(b.len(), len);
            assert_eq!(b.as_mut_ptr() as usize % 4096, 0);
            // SAFETY: the buffer owns `len` bytes.
            let bytes = unsafe { std::slice::from_raw_parts_mut(b.as_mut_ptr(), len) };
            assert!(bytes.iter().all(|&x| x == 0));
            bytes.fill(7);
        }
    }
}
