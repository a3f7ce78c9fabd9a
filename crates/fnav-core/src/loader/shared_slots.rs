//! Shared output memory that forked DataLoader workers write batches into and the main process
//! reads in place, then hands back for reuse.
//!
//! Why: a worker's batch reaches the main process through shared memory. Fresh shared memory per
//! batch costs a page fault per 4 KiB on first touch (measured on the 2-core VM: ~1.5 ms per MiB,
//! more than decoding the frames that fill it), and copying a private batch into it costs the
//! faults plus the copy. Slots that live as long as the dataset are faulted once and reused.
//!
//! The region is one `MAP_SHARED | MAP_ANONYMOUS | MAP_NORESERVE` mapping made before the
//! workers fork, so parent and children see the same pages at the same address; only touched
//! pages take memory. A header page holds one 64-bit state word per slot:
//! `generation << 32 | holder`, where the holder is 0 (free), the pid of the worker that claimed
//! it (being written, or in flight to the main process), or [`RECEIVED`] (held by the main
//! process). Every transition is a compare-and-swap on that word, so two processes can never
//! both own a slot, and a batch whose slot was taken over is detected, never read:
//!
//! - `claim` (worker): free → (gen + 1, pid); also takes over a slot claimed by a process that
//!   no longer exists (its batch was never received: the iterator that would have read it was
//!   shut down).
//! - `receive` (main): (gen, pid) → (gen, RECEIVED); fails if the slot changed hands.
//! - `release` (main, when the last tensor viewing the slot is gone): (gen, RECEIVED) → (gen, 0).
//! - `abandon` (worker, when filling failed): (gen, pid) → (gen, 0).

use std::sync::atomic::{AtomicU64, Ordering};

use crate::error::{FnavError, Result};

/// The holder value of a slot held by the main process.
pub const RECEIVED: u32 = u32::MAX;
const FREE: u32 = 0;
const HEADER: usize = 4096;
const MAX_SLOTS: usize = HEADER / 8;
/// Slots start on 2 MiB boundaries.
const SLOT_ALIGN: usize = 2 << 20;

pub struct SharedSlots {
    base: *mut u8,
    len: usize,
    slots: usize,
    slot_bytes: usize,
}

// SAFETY: the value owns its mapping (unmapped once, in Drop) and holds no thread-bound state; the
// pointer stays valid wherever the value moves.
unsafe impl Send for SharedSlots {}
// SAFETY: &self methods touch the mapping only through atomic state words (header page) and hand
// out slot pointers whose use is arbitrated by those words; nothing is mutated non-atomically.
unsafe impl Sync for SharedSlots {}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Claim {
    pub slot: usize,
    pub generation: u32,
}

fn word(generation: u32, holder: u32) -> u64 {
    ((generation as u64) << 32) | holder as u64
}

fn split(w: u64) -> (u32, u32) {
    ((w >> 32) as u32, w as u32)
}

fn process_exists(pid: u32) -> bool {
    // SAFETY: kill with signal 0 only checks for existence and permission.
    let r = unsafe { libc::kill(pid as libc::pid_t, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH)
}

impl SharedSlots {
    /// Reserves `slots` slots of `slot_bytes` each (rounded up to 2 MiB). Address space only:
    /// memory is taken as slots are written.
    pub fn new(slots: usize, slot_bytes: usize) -> Result<SharedSlots> {
        if slots == 0 || slots > MAX_SLOTS {
            return Err(FnavError::option("shared_slots", format!("between 1 and {MAX_SLOTS} slots, not {slots}")));
        }
        if slot_bytes == 0 {
            return Err(FnavError::option("slot_bytes", "must be positive"));
        }
        let slot_bytes = slot_bytes.div_ceil(SLOT_ALIGN) * SLOT_ALIGN;
        let len = slots
            .checked_mul(slot_bytes)
            .and_then(|n| n.checked_add(SLOT_ALIGN))
            .ok_or_else(|| FnavError::option("slot_bytes", "slots × slot size overflows the address space"))?;
        // SAFETY: a fresh anonymous mapping; no existing memory is affected.
        let base = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED | libc::MAP_ANONYMOUS | libc::MAP_NORESERVE,
                -1,
                0,
            )
        };
        if base == libc::MAP_FAILED {
            return Err(FnavError::resource(format!(
                "shared slots: cannot reserve {} GiB of address space",
                len >> 30
            )));
        }
        Ok(SharedSlots { base: base as *mut u8, len, slots, slot_bytes })
    }

    pub fn slots(&self) -> usize {
        self.slots
    }

    pub fn slot_bytes(&self) -> usize {
        self.slot_bytes
    }

    fn state(&self, slot: usize) -> &AtomicU64 {
        assert!(slot < self.slots);
        // SAFETY: the header page is inside the mapping, 8-byte aligned, and only ever accessed
        // atomically.
        unsafe { &*(self.base as *const AtomicU64).add(slot) }
    }

    /// The (generation, holder) of a slot, for diagnostics and tests.
    pub fn status(&self, slot: usize) -> (u32, u32) {
        split(self.state(slot).load(Ordering::Acquire))
    }

    /// Claims a slot able to hold `bytes` for process `pid`, or None if all are taken (or the
    /// batch is larger than a slot): the caller then falls back to fresh memory.
    pub fn claim(&self, pid: u32, bytes: usize) -> Option<Claim> {
        if bytes > self.slot_bytes || pid == FREE || pid == RECEIVED {
            return None;
        }
        for slot in 0..self.slots {
            let state = self.state(slot);
            let current = state.load(Ordering::Acquire);
            let (generation, holder) = split(current);
            let takeable = holder == FREE || (holder != RECEIVED && holder != pid && !process_exists(holder));
            if !takeable {
                continue;
            }
            let next = generation.wrapping_add(1);
            if state.compare_exchange(current, word(next, pid), Ordering::AcqRel, Ordering::Acquire).is_ok() {
                return Some(Claim { slot, generation: next });
            }
        }
        None
    }

    /// The first byte of a slot (`slot_bytes()` long). Writing it is for the slot's owner only:
    /// a successful `claim` or `receive` not yet released or abandoned.
    pub fn slot_ptr(&self, slot: usize) -> *mut u8 {
        assert!(slot < self.slots);
        // SAFETY: slot < slots, so the offset is inside the mapping.
        unsafe { self.base.add(SLOT_ALIGN + slot * self.slot_bytes) }
    }

    /// Takes over a slot a worker sent (main process). Fails if it is no longer that worker's
    /// batch.
    pub fn receive(&self, claim: Claim, pid: u32) -> Result<()> {
        self.state(claim.slot)
            .compare_exchange(
                word(claim.generation, pid),
                word(claim.generation, RECEIVED),
                Ordering::AcqRel,
                Ordering::Acquire,
            )
            .map(|_| ())
            .map_err(|now| {
                let (g, h) = split(now);
                FnavError::LostSlot {
                    slot: claim.slot,
                    message: format!(
                        "changed hands before its batch was read (sent as generation {} by pid {pid}, now generation \
                         {g} held by {h}); the batch is lost, not replaced",
                        claim.generation
                    ),
                }
            })
    }

    /// Hands a received slot back for reuse (main process, once nothing views it).
    pub fn release(&self, claim: Claim) -> bool {
        self.state(claim.slot)
            .compare_exchange(
                word(claim.generation, RECEIVED),
                word(claim.generation, FREE),
                Ordering::AcqRel,
                Ordering::Acquire,
            )
            .is_ok()
    }

    /// Frees a slot the worker claimed but will not send.
    pub fn abandon(&self, claim: Claim, pid: u32) -> bool {
        self.state(claim.slot)
            .compare_exchange(
                word(claim.generation, pid),
                word(claim.generation, FREE),
                Ordering::AcqRel,
                Ordering::Acquire,
            )
            .is_ok()
    }
}

impl Drop for SharedSlots {
    fn drop(&mut self) {
        // SAFETY: the mapping was made by `new` with this length and is unmapped once.
        unsafe { libc::munmap(self.base as *mut libc::c_void, self.len) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_slot_goes_claim_receive_release_and_is_reused() {
        let s = SharedSlots::new(2, 1000).unwrap();
        assert_eq!(s.slot_bytes(), 2 << 20);
        let me = std::process::id();
        let a = s.claim(me, 100).unwrap();
        let b = s.claim(me, 100).unwrap();
        assert_ne!(a.slot, b.slot);
        assert!(s.claim(me, 100).is_none(), "both taken");
        assert!(s.claim(me, (2 << 20) + 1).is_none(), "too big for a slot");
        s.receive(a, me).unwrap();
        assert!(s.claim(me, 100).is_none(), "received is still held");
        assert!(s.release(a));
        let c = s.claim(me, 100).unwrap();
        assert_eq!((c.slot, c.generation), (a.slot, a.generation + 1));
        // The old generation can be neither received nor released.
        assert!(s.receive(a, me).is_err());
        assert!(!s.release(a));
        assert!(s.abandon(c, me));
        assert_eq!(s.status(c.slot).1, FREE);
    }

    #[test]
    fn a_slot_of_a_dead_claimer_is_taken_over_and_its_batch_refused() {
        let s = SharedSlots::new(1, 4096).unwrap();
        // A pid that does not exist (pid_max is below 2^22 on Linux).
        let dead = (1 << 22) + 12345;
        let lost = s.claim(dead, 10).unwrap();
        let me = std::process::id();
        let mine = s.claim(me, 10).unwrap();
        assert_eq!(mine.slot, lost.slot);
        let err = s.receive(lost, dead).unwrap_err().to_string();
        assert!(err.contains("changed hands"), "{err}");
        s.receive(mine, me).unwrap();
    }

    #[test]
    fn writes_in_a_forked_child_are_seen_by_the_parent() {
        let s = SharedSlots::new(1, 4096).unwrap();
        // SAFETY: the child only writes to the shared mapping and exits without unwinding.
        let pid = unsafe { libc::fork() };
        assert!(pid >= 0);
        if pid == 0 {
            let c = s.claim(std::process::id(), 4).unwrap();
            // SAFETY: the child owns the slot it claimed, which is at least 4 bytes.
            unsafe { std::ptr::copy_nonoverlapping(b"fnav".as_ptr(), s.slot_ptr(c.slot), 4) };
            // SAFETY: _exit ends the child without running the test harness's destructors.
            unsafe { libc::_exit(0) };
        }
        let mut status = 0;
        // SAFETY: waits for the child forked above; `status` is a valid out-pointer.
        unsafe { libc::waitpid(pid, &mut status, 0) };
        let (generation, holder) = s.status(0);
        assert_eq!(holder, pid as u32);
        s.receive(Claim { slot: 0, generation }, pid as u32).unwrap();
        // SAFETY: the slot was received by this process and the child has exited.
        assert_eq!(unsafe { std::slice::from_raw_parts(s.slot_ptr(0), 4) }, b"fnav");
    }
}
