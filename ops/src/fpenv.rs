//! Floating-point environment for inference: flush denormals to zero.
//!
//! Subnormal (denormal) `f32` values — magnitudes below `f32::MIN_POSITIVE` ≈ 1.18e-38 — take
//! a microcode assist on x86 that can make one multiply-add 10–100× slower. A weight file or
//! an activation that drifts into that range would make inference latency depend on the
//! data. stairnet therefore runs inference with two MXCSR bits set on x86-64:
//!
//! * **FTZ** (flush to zero, bit 15): a result that would be subnormal is written as ±0;
//! * **DAZ** (denormals are zero, bit 6): a subnormal input operand is read as ±0.
//!
//! This is a deliberate numeric policy: it changes results only where a value or an
//! intermediate is below 1.18e-38 in magnitude, which is far below the precision of any
//! logit. [`DenormalGuard`] sets both bits and restores the previous MXCSR when dropped;
//! sessions hold one around every run and set the bits once on each thread of their own
//! worker pool ([`init_worker_thread`]). [`set_flush_denormals`] turns the policy off
//! process-wide (for benchmarks and for callers that need IEEE subnormals).
//!
//! On targets other than x86-64, and under Miri (which has no inline assembly), everything
//! here is a no-op and [`mxcsr`] returns `None`. (AArch64 has the equivalent FPCR.FZ bit; it
//! is not set yet.)
//!
//! # Caveat: Rust's floating-point model
//!
//! Rust (and LLVM) assume the default floating-point environment. The documentation of
//! `core::arch::x86_64::_mm_setcsr` calls changing the denormals-are-zero flag from Rust code
//! undefined behaviour, because the compiler may constant-fold or move float operations as
//! if the bits were clear. What that can mean here is limited to *values*: an operation the
//! compiler evaluated at compile time, or moved across the guard, may keep a subnormal that
//! the hardware would have flushed (or flush one it would have kept). No index, length or
//! pointer in stairnet is computed from a float, so no memory access depends on it. Both asm
//! blocks act as compiler memory barriers, so every kernel result *stored to memory* inside
//! the guard is computed inside it; a pure computation whose result is only used after the
//! guard is dropped may not be (a unit test below shows this). This is
//! the same trade-off audio and DSP code in Rust makes; the numeric-policy tests
//! (`tests/numeric_policy.rs`) check that results with flushing stay within tolerance of the
//! unflushed reference.

use std::marker::PhantomData;
use std::sync::atomic::{AtomicBool, Ordering};

/// MXCSR bit 15: flush-to-zero.
pub const MXCSR_FTZ: u32 = 1 << 15;
/// MXCSR bit 6: denormals-are-zero.
pub const MXCSR_DAZ: u32 = 1 << 6;

/// Process-wide switch read by [`DenormalGuard::new`] and [`init_worker_thread`].
static FLUSH_DENORMALS: AtomicBool = AtomicBool::new(true);

/// Turns the flush-denormals policy on (the default) or off for guards created and worker
/// pools started from now on. Threads already running with the bits set keep them (a
/// session's pool threads live as long as the session), so benchmark with a session created
/// after the call.
pub fn set_flush_denormals(enabled: bool) {
    FLUSH_DENORMALS.store(enabled, Ordering::SeqCst);
}

/// Whether the flush-denormals policy is on (see [`set_flush_denormals`]).
pub fn flush_denormals() -> bool {
    FLUSH_DENORMALS.load(Ordering::SeqCst)
}

/// Whether this build can set FTZ/DAZ (x86-64, not under Miri).
pub const SUPPORTED: bool = cfg!(all(target_arch = "x86_64", not(miri)));

#[cfg(all(target_arch = "x86_64", not(miri)))]
mod imp {
    /// Reads MXCSR with `stmxcsr`.
    pub fn get() -> u32 {
        let mut v: u32 = 0;
        // SAFETY: `stmxcsr` stores the 4-byte MXCSR register to the memory operand, which is a
        // live, writable, 4-byte-aligned local `u32`. SSE is part of the x86-64 baseline, so
        // the instruction always exists. It touches no other memory, no stack and no flags.
        unsafe {
            std::arch::asm!(
                "stmxcsr [{p}]",
                p = in(reg) std::ptr::addr_of_mut!(v),
                options(nostack, preserves_flags)
            );
        }
        v
    }

    /// Writes MXCSR with `ldmxcsr`.
    ///
    /// Callers pass either a value read by [`get`] or such a value with FTZ (bit 15) and/or
    /// DAZ (bit 6) set; both bits exist on every x86-64 CPU, so no reserved bit is ever set
    /// (a reserved bit would raise #GP).
    pub fn set(v: u32) {
        // SAFETY: `ldmxcsr` loads MXCSR from the memory operand, a live 4-byte local. The value
        // is valid per the contract above (no reserved bits). The instruction changes only
        // the floating-point control/status state of this thread; the consequences of running
        // Rust code with FTZ/DAZ set are discussed in the module documentation ("Caveat").
        unsafe {
            std::arch::asm!(
                "ldmxcsr [{p}]",
                p = in(reg) std::ptr::addr_of!(v),
                options(nostack, preserves_flags)
            );
        }
    }
}

/// The current thread's MXCSR, or `None` where it does not exist (not x86-64, or Miri).
pub fn mxcsr() -> Option<u32> {
    #[cfg(all(target_arch = "x86_64", not(miri)))]
    {
        Some(imp::get())
    }
    #[cfg(not(all(target_arch = "x86_64", not(miri))))]
    {
        None
    }
}

/// Whether FTZ and DAZ are both set on the current thread (`false` where unsupported).
pub fn denormals_flushed_on_this_thread() -> bool {
    mxcsr().is_some_and(|m| m & (MXCSR_FTZ | MXCSR_DAZ) == MXCSR_FTZ | MXCSR_DAZ)
}

/// Sets FTZ and DAZ on the current thread, without restoring them later, if the policy is on
/// ([`flush_denormals`]). For threads owned by the engine — a session passes this to its
/// rayon pool's `start_handler`, so every worker runs with the bits from its first task.
pub fn init_worker_thread() {
    #[cfg(all(target_arch = "x86_64", not(miri)))]
    if flush_denormals() {
        imp::set(imp::get() | MXCSR_FTZ | MXCSR_DAZ);
    }
}

/// Sets FTZ and DAZ on the current thread while alive; restores the previous MXCSR on drop.
///
/// Not `Send`: MXCSR is per thread, so the guard must be dropped on the thread that created
/// it. Guards nest (each restores what it found). When the policy is off
/// ([`set_flush_denormals`]`(false)`) or the target has no MXCSR, the guard does nothing.
#[must_use = "the previous floating-point mode is restored when the guard is dropped"]
#[derive(Debug)]
pub struct DenormalGuard {
    /// MXCSR to restore, if this guard changed it.
    #[cfg_attr(not(all(target_arch = "x86_64", not(miri))), allow(dead_code))]
    restore: Option<u32>,
    /// `*const ()` makes the guard `!Send` and `!Sync`.
    _thread_bound: PhantomData<*const ()>,
}

impl DenormalGuard {
    /// Sets FTZ and DAZ on the current thread if the policy is on.
    pub fn new() -> DenormalGuard {
        #[cfg(all(target_arch = "x86_64", not(miri)))]
        let restore = if flush_denormals() {
            let prev = imp::get();
            let wanted = prev | MXCSR_FTZ | MXCSR_DAZ;
            if wanted != prev {
                imp::set(wanted);
                Some(prev)
            } else {
                None
            }
        } else {
            None
        };
        #[cfg(not(all(target_arch = "x86_64", not(miri))))]
        let restore = None;
        DenormalGuard { restore, _thread_bound: PhantomData }
    }

    /// Whether this guard changed MXCSR (and will restore it).
    pub fn changed_mode(&self) -> bool {
        self.restore.is_some()
    }
}

impl Default for DenormalGuard {
    fn default() -> Self {
        DenormalGuard::new()
    }
}

impl Drop for DenormalGuard {
    fn drop(&mut self) {
        #[cfg(all(target_arch = "x86_64", not(miri)))]
        if let Some(prev) = self.restore {
            // Keep the exception (sticky status) flags raised meanwhile; restore the controls.
            const STATUS: u32 = 0x3F;
            imp::set((prev & !STATUS) | (imp::get() & STATUS));
        }
    }
}

/// Runs `f` with FTZ and DAZ set on the current thread (if the policy is on), restoring the
/// previous mode afterwards, also when `f` panics.
pub fn with_denormals_flushed<R>(f: impl FnOnce() -> R) -> R {
    let _guard = DenormalGuard::new();
    f()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The smallest positive subnormal times 2^20, still subnormal.
    fn subnormal() -> f32 {
        std::hint::black_box(f32::from_bits(1 << 20))
    }

    #[test]
    fn guard_sets_and_restores() {
        let before = mxcsr();
        {
            let g = DenormalGuard::new();
            if SUPPORTED && flush_denormals() {
                assert!(denormals_flushed_on_this_thread());
                assert!(g.changed_mode() || before.is_some_and(|m| m & MXCSR_FTZ != 0));
            }
            {
                let _inner = DenormalGuard::new();
            }
            if SUPPORTED && flush_denormals() {
                assert!(denormals_flushed_on_this_thread(), "inner guard must not clear the bits");
            }
        }
        assert_eq!(mxcsr().map(|m| m & !0x3F), before.map(|m| m & !0x3F));
    }

    #[test]
    fn flushing_changes_only_subnormal_results() {
        let x = subnormal();
        let normal = std::hint::black_box(3.0f32);
        // `black_box` on the results pins the multiplies inside the guard: pure float
        // arithmetic whose result is only used later may otherwise be computed after the
        // guard restored MXCSR (the caveat in the module documentation, observed here).
        let (flushed, kept) = with_denormals_flushed(|| {
            (std::hint::black_box(std::hint::black_box(x) * normal), std::hint::black_box(normal * normal))
        });
        assert_eq!(kept, 9.0);
        if SUPPORTED && flush_denormals() {
            assert_eq!(flushed, 0.0, "DAZ/FTZ should flush {x:e} * 3");
        }
        // Outside the guard IEEE subnormals are back.
        assert!(std::hint::black_box(x) * normal > 0.0);
    }

    #[test]
    fn restored_after_a_panic() {
        let before = mxcsr().map(|m| m & !0x3F);
        let r = std::panic::catch_unwind(|| with_denormals_flushed(|| panic!("boom")));
        assert!(r.is_err());
        assert_eq!(mxcsr().map(|m| m & !0x3F), before);
    }

    #[test]
    fn worker_init_sets_the_bits_on_its_thread_only() {
        let main_before = mxcsr();
        let on_worker = std::thread::spawn(|| {
            init_worker_thread();
            denormals_flushed_on_this_thread()
        })
        .join()
        .expect("thread");
        assert_eq!(on_worker, SUPPORTED && flush_denormals());
        assert_eq!(mxcsr().map(|m| m & !0x3F), main_before.map(|m| m & !0x3F));
    }
}
