//! The one batch driver: splits a range of paths into batches, samples their initial
//! conditions, hands each batch to a backend's kernel ("run these paths") and passes the
//! results on in path order. Every backend — the GPU engine, the CPU lane kernel and
//! twins, the `f64` reference — runs under it, so batching behaves the same everywhere.

use super::BatchResult;
use crate::error::Result;
use crate::scenario::Resolved;
use rayon::prelude::*;

/// A progress callback: gets path-steps done, returns false to stop the run.
pub type Progress<'a> = dyn Fn(u64) -> bool + Sync + 'a;

/// A backend's kernel: runs a batch of consecutive paths from given initial conditions
/// through every step of the run.
pub trait PathKernel {
    /// Paths per batch when the caller does not choose.
    fn default_batch(&self, res: &Resolved) -> u32;

    /// The largest batch this backend can take (device limits); the driver never exceeds
    /// it, whatever the caller asked for (default: no limit).
    fn max_batch(&self, _res: &Resolved) -> u32 {
        u32::MAX
    }

    /// Runs paths `offset .. offset + n` from `init` (`n × N·n`, as sampled in `f64`).
    /// `progress` is called with path-steps done; when it returns false the kernel stops
    /// and returns [`crate::Error::Interrupted`].
    fn run_batch(&mut self, res: &Resolved, offset: u32, init: &[f64], progress: &Progress<'_>) -> Result<BatchResult>;
}

/// The initial conditions of paths `first .. first + n`, flat (`n × N·n`).
pub fn sample_initial_conditions(res: &Resolved, first: u32, n: u32) -> Vec<f64> {
    (first..first + n).into_par_iter().flat_map_iter(|p| res.init.sample(&res.system.targets, res.scenario.seed, p)).collect()
}

/// Runs paths `first .. first + count` on `kernel` in batches of `batch` paths (default:
/// the kernel's own choice), within the kernel's limit; `on_batch` sees each finished
/// batch in path order. A batch's numbers never depend on where the batches split.
pub fn drive(
    res: &Resolved,
    kernel: &mut dyn PathKernel,
    first: u32,
    count: u32,
    batch: Option<u32>,
    progress: &Progress<'_>,
    on_batch: &mut dyn FnMut(BatchResult) -> Result<()>,
) -> Result<()> {
    let batch = batch.unwrap_or_else(|| kernel.default_batch(res)).min(kernel.max_batch(res)).max(1);
    let end = first as u64 + count as u64;
    let mut offset = first;
    while (offset as u64) < end {
        let n = (batch as u64).min(end - offset as u64) as u32;
        let init = sample_initial_conditions(res, offset, n);
        let b = kernel.run_batch(res, offset, &init, progress)?;
        debug_assert_eq!((b.path_offset, b.n_paths), (offset, n));
        on_batch(b)?;
        offset += n;
    }
    Ok(())
}

/// Every path of the run (`0 .. paths`) on `kernel` in batches of `batch` (default: the
/// kernel's choice), the batches collected in path order (for tests and checks that
/// need the raw results).
pub fn drive_all(res: &Resolved, kernel: &mut dyn PathKernel, batch: Option<u32>) -> Result<Vec<BatchResult>> {
    let mut out = Vec::new();
    drive(res, kernel, 0, res.scenario.paths as u32, batch, &|_| true, &mut |b| {
        out.push(b);
        Ok(())
    })?;
    Ok(out)
}
