//! The bodies of the command-line subcommands other than `serve`, `reproduce` and `bench`:
//! read JSON (stdin or a file), call the library, write JSON. Refused input exits with
//! status 2 and the reason on stderr, as the service answers 4xx.

use std::io::Read;
use std::path::Path;
use std::process::ExitCode;

use crate::control::{self, cost};
use crate::imaging::{self, ImagingError, ImportOptions};
use crate::job;
use crate::model::problem::from_json_str;
use crate::model::ValidationError;
use crate::scenario;

/// Exit status 2: the input was refused (message on stderr).
pub const EXIT_BAD_INPUT: u8 = 2;

fn read_stdin() -> Result<String, ExitCode> {
    let mut s = String::new();
    std::io::stdin().read_to_string(&mut s).map_err(|e| {
        eprintln!("reading stdin: {e}");
        ExitCode::FAILURE
    })?;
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

/// Prints `v` as one line of JSON. A closed stdout (`plan | head`) is an error to report,
/// not a panic (as `println!` would make it).
pub fn print_json(v: &impl serde::Serialize) -> ExitCode {
    match serde_json::to_string(v) {
        Ok(s) => print_text(&s),
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// Prints `text` and a newline; a closed stdout is reported, not a panic.
pub fn print_text(text: &str) -> ExitCode {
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

/// A job read on stdin, parsed and validated. `plan` refuses deliveries (`callback`,
/// `deliver`): only the service owes them, and a silently ignored one would be lost.
fn read_job(refuse_deliveries: bool) -> Result<control::ValidJob, ExitCode> {
    use crate::service::app::{outbound::NoDeliveries, Outbound};
    let text = read_stdin()?;
    from_json_str::<serde_json::Value>(&text)
        .and_then(control::parse_job)
        .and_then(|j| {
            if refuse_deliveries {
                NoDeliveries.admit(&j)?;
            }
            j.validate()
        })
        .map_err(|e| bad_input(&e))
}

/// `simulate`: `{problem | scenario, cuts}` on stdin, points and metrics out.
pub fn simulate() -> ExitCode {
    let text = match read_stdin() {
        Ok(t) => t,
        Err(code) => return code,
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

/// `plan`: a job on stdin, its result out. A job estimated over `max_memory` bytes is
/// refused before it runs, as the service refuses it (the same estimate and message).
pub fn plan(max_memory: u64) -> ExitCode {
    let job = match read_job(true) {
        Ok(j) => j,
        Err(code) => return code,
    };
    if let Err(e) = cost::admit(&job, max_memory) {
        return bad_input(&e);
    }
    print_json(&crate::planner::unsteered(|s| control::run_plan(&job, s)))
}

/// `estimate`: a job on stdin, `{memory_bytes, seconds}` out.
pub fn estimate() -> ExitCode {
    match read_job(false) {
        Ok(j) => print_json(&cost::estimate(&j)),
        Err(code) => code,
    }
}

/// `import`: the options file and the image in, `{problem, import}` out.
pub fn import(options: &Path, file: &Path) -> ExitCode {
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

/// `export`: `{problem, result}` on stdin, a .nii.gz written to `out`.
pub fn export(out: &Path, dz: Option<f64>, format: &str) -> ExitCode {
    let text = match read_stdin() {
        Ok(t) => t,
        Err(code) => return code,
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

/// `scenario`: the named scenario's problem, or the list of them.
pub fn scenario(name: Option<&str>, list: bool) -> ExitCode {
    let Some(name) = name.filter(|_| !list) else {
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
    };
    match scenario::problem(name) {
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
