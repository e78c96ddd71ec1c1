//! The `ablation-planner` command line: `serve` (default), `simulate`, `plan`, `scenario`,
//! `import`, `export`, `reproduce`, `bench`. A thin shell over the library: read JSON, call,
//! write JSON.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use ablation_planner::imaging::{self, ImagingError, ImportOptions};
use ablation_planner::job;
use ablation_planner::model::problem::from_json_str;
use ablation_planner::model::ValidationError;
use ablation_planner::scenario;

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
    Plan,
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

/// Exit status 2: the input was refused (message on stderr).
const EXIT_BAD_INPUT: u8 = 2;

fn read_stdin() -> Result<String, String> {
    let mut s = String::new();
    std::io::stdin()
        .read_to_string(&mut s)
        .map_err(|e| format!("reading stdin: {e}"))?;
    Ok(s)
}

fn bad_input(e: &ValidationError) -> ExitCode {
    eprintln!("invalid input: {e}");
    ExitCode::from(EXIT_BAD_INPUT)
}

fn bad_image(e: &ImagingError) -> ExitCode {
    eprintln!("invalid input: {e}");
    ExitCode::from(EXIT_BAD_INPUT)
}

/// `import`: the options file and the image in, `{problem, import}` out.
fn import(options: &Path, file: &Path) -> ExitCode {
    let opts = match std::fs::read_to_string(options) {
        Ok(t) => ImportOptions::from_json_str(&t),
        Err(e) => Err(ImagingError::invalid(
            "options",
            format!("cannot read the options file: {e}"),
        )),
    };
    let bytes = std::fs::read(file)
        .map_err(|e| ImagingError::invalid("file", format!("cannot read the image file: {e}")));
    match opts
        .and_then(|o| bytes.map(|b| (o, b)))
        .and_then(|(o, b)| imaging::import(&b, &o))
    {
        Ok(r) => print_json(&r),
        Err(e) => bad_image(&e),
    }
}

/// `export`: `{problem, result}` on stdin, a .nii.gz (or DICOM file) written to `out`.
fn export(out: &Path, dz: Option<f64>, format: &str) -> ExitCode {
    let text = match read_stdin() {
        Ok(t) => t,
        Err(e) => {
            eprintln!("{e}");
            return ExitCode::FAILURE;
        }
    };
    let bytes = match imaging::ExportRequest::from_json_str(&text)
        .and_then(|r| r.export_as(format, dz, text.as_bytes()))
    {
        Ok(b) => b,
        Err(e) => return bad_image(&e),
    };
    match std::fs::write(out, bytes) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: writing {}: {e}", out.display());
            ExitCode::FAILURE
        }
    }
}

/// Prints `v` as one line of JSON. A closed stdout (`plan | head`) is an error to report,
/// not a panic (as `println!` would make it).
fn print_json(v: &impl serde::Serialize) -> ExitCode {
    match serde_json::to_string(v) {
        Ok(s) => print_text(&s),
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// Prints `text` and a newline; a closed stdout is reported, not a panic.
fn print_text(text: &str) -> ExitCode {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let written = writeln!(out, "{text}").and_then(|()| out.flush());
    match written.map_err(|e| format!("writing the result: {e}")) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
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
        Some(Command::Simulate) => {
            let text = match read_stdin() {
                Ok(t) => t,
                Err(e) => {
                    eprintln!("{e}");
                    return ExitCode::FAILURE;
                }
            };
            let req: job::SimulateRequest = match from_json_str(&text) {
                Ok(r) => r,
                Err(e) => return bad_input(&e),
            };
            match job::simulate(&req) {
                Ok(r) => print_json(&r),
                Err(e) => bad_input(&e),
            }
        }
        Some(Command::Plan) => {
            let text = match read_stdin() {
                Ok(t) => t,
                Err(e) => {
                    eprintln!("{e}");
                    return ExitCode::FAILURE;
                }
            };
            let job = match from_json_str::<serde_json::Value>(&text)
                .and_then(ablation_planner::control::parse_job)
            {
                Ok(j) => j,
                Err(e) => return bad_input(&e),
            };
            match ablation_planner::control::plan(&job) {
                Ok(r) => print_json(&r),
                Err(e) => bad_input(&e),
            }
        }
        Some(Command::Estimate) => {
            let text = match read_stdin() {
                Ok(t) => t,
                Err(e) => {
                    eprintln!("{e}");
                    return ExitCode::FAILURE;
                }
            };
            let job = match from_json_str::<serde_json::Value>(&text)
                .and_then(ablation_planner::control::parse_job)
                .and_then(|j| j.validate())
            {
                Ok(j) => j,
                Err(e) => return bad_input(&e),
            };
            print_json(&ablation_planner::control::cost::estimate(&job))
        }
        Some(Command::Import { options, file }) => import(&options, &file),
        Some(Command::Export { out, dz, format }) => export(&out, dz, &format),
        Some(Command::Reproduce { seed }) => {
            ablation_planner::report::reproduce::reproduce(seed);
            ExitCode::SUCCESS
        }
        Some(Command::Bench(args)) => ablation_planner::report::bench::bench(args),
        Some(Command::Scenario { name, list }) => {
            if list || name.is_none() {
                let lines: Vec<String> = scenario::SCENARIOS
                    .iter()
                    .map(|s| {
                        format!(
                            "{:<12} {}-D {:>6} points  {}",
                            s.name, s.dims, s.points, s.description
                        )
                    })
                    .collect();
                return print_text(&lines.join("\n"));
            }
            let name = name.unwrap_or_default();
            match scenario::problem(&name) {
                Some(p) => print_json(&p),
                None => bad_input(&ValidationError::one(
                    "name",
                    format!(
                        "unknown scenario {name:?}; known: {}",
                        scenario::names().collect::<Vec<_>>().join(", ")
                    ),
                )),
            }
        }
    }
}
