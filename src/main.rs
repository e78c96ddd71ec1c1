//! The `ablation-planner` command line: `serve` (default), `simulate`, `plan`, `scenario`,
//! `import`, `export`, `reproduce`, `bench`. Only the argument parsing lives here; the
//! bodies are in [`ablation_planner::cli`].

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use ablation_planner::cli;
use ablation_planner::service::config::parse_size;

#[derive(Parser)]
#[command(
    name = "ablation-planner",
    version,
    about = "Planning service for robotic laser surgery"
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Run the HTTP service (the default when no subcommand is given).
    Serve(ablation_planner::service::ServeArgs),
    /// Forward model: reads {"problem" | "scenario", "cuts"} on stdin, writes points and metrics.
    Simulate,
    /// Plans a job read on stdin ({"problem" | "scenario", "planner", "control"?, "seed"?}) and
    /// writes {"cuts", "points", "metrics", "stats"}. `deadline_s` stops it with its best plan
    /// so far.
    Plan {
        /// Refuse (exit status 2) a job estimated to need more memory at peak than this
        /// (bytes, or with a unit: 512MiB, 4GiB), as the service does.
        #[arg(long, env = "ABLATION_MAX_JOB_MEMORY", default_value = "4GiB", value_parser = parse_size)]
        max_job_memory: usize,
    },
    /// Sizes a job read on stdin without running it: writes the estimate the service checks
    /// against `--max-job-memory` ({"memory_bytes", "seconds"}, seconds of one round).
    Estimate,
    /// Runs the paper's experiments (Tables I and II) with both planners and prints them
    /// beside the paper's figures.
    Reproduce {
        /// Seed of every run.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Side-by-side benchmark against the peers in ../shared/peers (python3 with numpy and
    /// scipy), and the 3-D tumour's time and peak memory. Prints figures and ratios.
    Bench(ablation_planner::report::bench::BenchArgs),
    /// Imports a NIfTI-1 label map (.nii, .nii.gz) or a DICOM RT Structure Set as a planning
    /// problem and writes {"problem", "import"} (the import report).
    Import {
        /// Options JSON file: {"target", "avoid"?, "frame"?, "grid"?, "floor_margin"?,
        /// "avoid_margin"?, "tissue"?, "laser"?}.
        #[arg(long)]
        options: PathBuf,
        /// The label map or structure set.
        file: PathBuf,
    },
    /// Writes a plan's result as a NIfTI-1 label volume on the planning frame (1 removed,
    /// 2 target left, 3 overcut), or as DICOM RTSTRUCT or SEG; reads {"problem", "result"}
    /// on stdin.
    Export {
        /// Where to write the .nii.gz (or .dcm).
        #[arg(long)]
        out: PathBuf,
        /// Voxel height along the laser axis, mm (default: the grid's x cell size).
        #[arg(long)]
        dz: Option<f64>,
        /// nifti (.nii.gz), rtstruct or seg (DICOM, for a problem imported from images).
        #[arg(long, default_value = "nifti")]
        format: String,
    },
    /// Prints a canonical scenario's problem JSON.
    Scenario {
        /// square-well, sawtooth, two-cut or tumor-3d
        name: Option<String>,
        /// List the scenarios instead.
        #[arg(long)]
        list: bool,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if !matches!(cli.command, None | Some(Command::Serve(_))) {
        // The service sets up its own logging; the other commands log warnings (RUST_LOG
        // overrides, e.g. RUST_LOG=debug shows each planning round) to stderr.
        let _ = tracing_subscriber::fmt()
            .with_env_filter(
                tracing_subscriber::EnvFilter::try_from_default_env()
                    .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
            )
            .with_writer(std::io::stderr)
            .try_init();
    }
    match cli.command {
        None => {
            // `ablation-planner` alone is `ablation-planner serve` with its defaults/env.
            let args = match Cli::try_parse_from(["ablation-planner", "serve"]) {
                Ok(Cli {
                    command: Some(Command::Serve(a)),
                }) => a,
                Ok(_) => unreachable!("parsed serve"),
                Err(e) => e.exit(),
            };
            ablation_planner::service::run(args)
        }
        Some(Command::Serve(args)) => ablation_planner::service::run(args),
        Some(Command::Simulate) => cli::simulate(),
        Some(Command::Plan { max_job_memory }) => cli::plan(max_job_memory as u64),
        Some(Command::Estimate) => cli::estimate(),
        Some(Command::Import { options, file }) => cli::import(&options, &file),
        Some(Command::Export { out, dz, format }) => cli::export(&out, dz, &format),
        Some(Command::Reproduce { seed }) => {
            ablation_planner::report::reproduce::reproduce(seed);
            ExitCode::SUCCESS
        }
        Some(Command::Bench(args)) => ablation_planner::report::bench::bench(args),
        Some(Command::Scenario { name, list }) => cli::scenario(name.as_deref(), list),
    }
}
