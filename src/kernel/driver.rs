//! The one batch driver: splits a range of paths into batches and hands them to a
//! backend's kernel, which samples their initial conditions and runs them ("run these
//! paths"; one at a time, or overlapped where the backend can) and passes the results
//! on in path order. Every backend — the GPU engine, the CPU lane kernel and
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
    fn run_batch(
        &mut self,
        res: &Resolved,
        offset: u32,
        init: &[f64],
        progress: &Progress<'_>,
    ) -> Result<BatchResult>;

    /// Runs the batches `(first path, paths)` in order, handing each finished one to
    /// `on_batch`: by default one at a time (sample its initial conditions, run it, hand
    /// it on). A backend that can overlap a batch's device work with the host's work on
    /// its neighbours overrides this; a path's numbers are the same either way.
    fn run_batches(
        &mut self,
        res: &Resolved,
        batches: &[(u32, u32)],
        progress: &Progress<'_>,
        on_batch: &mut dyn FnMut(BatchResult) -> Result<()>,
    ) -> Result<()> {
        for &(offset, n) in batches {
            let init = sample_initial_conditions(res, offset, n);
            on_batch(self.run_batch(res, offset, &init, progress)?)?;
        }
        Ok(())
    }
}

/// The initial conditions of paths `first .. first + n`, flat (`n × N·n`).
pub fn sample_initial_conditions(res: &Resolved, first: u32, n: u32) -> Vec<f64> {
    (first..first + n)
        .into_par_iter()
        .flat_map_iter(|p| res.init.sample(&res.system.targets, res.scenario.seed, p))
        .collect()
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
    let batch =
        batch.unwrap_or_else(|| kernel.default_batch(res)).min(kernel.max_batch(res)).max(1);
    let batches = split_batches(first, count, batch);
    let mut next = 0;
    kernel.run_batches(res, &batches, progress, &mut |b| {
        assert_eq!(
            (b.path_offset, b.n_paths),
            batches[next],
            "a backend handed on a batch out of order"
        );
        next += 1;
        on_batch(b)
    })
}

/// Paths `first .. first + count` as consecutive batches `(first path, paths)` of
/// `batch` paths (the last one shorter).
pub fn split_batches(first: u32, count: u32, batch: u32) -> Vec<(u32, u32)> {
    let end = first as u64 + count as u64;
    let mut out = Vec::new();
    let mut offset = first as u64;
    while offset < end {
        let n = (batch.max(1) as u64).min(end - offset);
        out.push((offset as u32, n as u32));
        offset += n;
    }
    out
}

/// Every path of the run (`0 .. paths`) on `kernel` in batches of `batch` (default: the
/// kernel's choice), the batches collected in path order (for tests and checks that
/// need the raw results).
pub fn drive_all(
    res: &Resolved,
    kernel: &mut dyn PathKernel,
    batch: Option<u32>,
) -> Result<Vec<BatchResult>> {
    let mut out = Vec::new();
    drive(res, kernel, 0, res.scenario.paths as u32, batch, &|_| true, &mut |b| {
        out.push(b);
        Ok(())
    })?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::split_batches;

    #[test]
    fn batches_cover_the_range_once_in_order() {
        assert_eq!(split_batches(10, 25, 10), vec![(10, 10), (20, 10), (30, 5)]);
        assert_eq!(split_batches(0, 7, 100), vec![(0, 7)]);
        assert!(split_batches(3, 0, 5).is_empty());
        // The last path index u32::MAX − 1 still fits.
        assert_eq!(
            split_batches(u32::MAX - 3, 3, 2),
            vec![(u32::MAX - 3, 2), (u32::MAX - 1, 2 - 1)]
        );
    }
}
