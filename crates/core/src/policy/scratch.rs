//! Per-thread scratch buffers for herd's fused ops: a buffer each thread keeps between calls,
//! so that a kernel's temporaries (a convolution's receptive fields, a product written
//! column-major before it is moved into place) cost no allocation per call.

use std::cell::RefCell;
use std::thread::LocalKey;

/// One kind of scratch buffer (declare it with `thread_local!`).
pub(crate) type Scratch = LocalKey<RefCell<Vec<f32>>>;

/// Runs `f` on this thread's buffer `key`, of at least `len` values (grown as needed, kept
/// between calls; its contents are whatever the last user left). A nested call on the same
/// buffer gets a fresh one of its own.
pub(crate) fn with_scratch<T>(key: &'static Scratch, len: usize, f: impl FnOnce(&mut [f32]) -> T) -> T {
    key.with(|cell| match cell.try_borrow_mut() {
        Ok(mut buf) => {
            if buf.len() < len {
                buf.resize(len, 0.0);
            }
            f(&mut buf[..len])
        }
        Err(_) => f(&mut vec![0.0; len]),
    })
}
