//! Parameter sweeps: a grid of scenarios run one cell after another on one engine, each
//! finished cell written to `sweep.csv` at once (atomically), so an interrupted sweep
//! resumes where it stopped.
//!
//! # Common random numbers
//! Every cell uses the same seed, so path p of every cell draws the same initial
//! condition (for random a(0)) and the same normal for (step, edge): differences between
//! cells come from the parameters, not from the noise. (Cells with a different dt or
//! graph map the same normals onto different times or edges.)
//!
//! [`grid`] parses the grid, [`csv`] owns the files, [`mod@run`] runs and merges.

pub mod csv;
pub mod grid;
pub mod run;

pub use csv::{
    cell_paths_name, cell_rows, read_meta, read_sweep, row_backends, SweepMeta, CELL_PATHS_PATTERN,
    SWEEP_COLUMNS, SWEEP_FILE, SWEEP_META,
};
pub use grid::{parse_values, Grid, Param, Value};
pub use run::{
    auto_cells_per_dispatch, estimate_cost, load_finished, merge_sweep, run_sweep, CostEstimate,
    MergedSweep, SweepOptions, SweepReport,
};
