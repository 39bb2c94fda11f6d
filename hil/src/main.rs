//! `avp-hil`: the test bench binary. Each subcommand lives in its own library module; add one
//! by adding a variant to `avp_hil::cli::Command` and a line to `dispatch`.

use std::process::ExitCode;

use avp_hil::cli::{Cli, Command};
use avp_hil::error::HilError;
use avp_hil::{bench, data::collect, data::render, eval::diagnose};
use clap::Parser;

fn dispatch(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Collect(a) => println!("{}", collect::run(&a)?),
        Command::Render(a) => {
            for f in render::run(&a)? {
                println!("{}", f.display());
            }
        }
        Command::Diagnose(a) => print!("{}", diagnose::table(&diagnose::run(&a)?)),
        Command::Bench(a) => println!("{}", bench::run(&a)?),
        Command::Mcu(a) => avp_hil::mcu_command::run(&a, &mut std::io::stdout().lock())?,
        Command::Eval(a) => print!("{}", avp_hil::eval::policy_eval::run_eval_command(&a)?),
        Command::Policy(a) => print!("{}", avp_hil::eval::policy_eval::run_policy_command(&a)?),
        Command::Probe(a) => print!("{}", avp_hil::eval::probe::run(&a)?),
        Command::Experiment(a) => println!("{}", avp_hil::experiment::run(&a)?),
    }
    Ok(())
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .init();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) if e.kind() == clap::error::ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand => {
            let _ = e.print();
            return ExitCode::from(2);
        }
        Err(e) if !e.use_stderr() => {
            // --help and --version.
            let _ = e.print();
            return ExitCode::SUCCESS;
        }
        Err(e) => {
            let text = e.to_string();
            let first = text.lines().next().unwrap_or("bad usage");
            eprintln!(
                "avp-hil: {}",
                first.strip_prefix("error: ").unwrap_or(first)
            );
            return ExitCode::from(2);
        }
    };
    match dispatch(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let host_bad_input = e.is::<avp_host::BadInput>();
            let code = e
                .downcast_ref::<HilError>()
                .map_or(if host_bad_input { 2 } else { 1 }, HilError::exit_code);
            let msg = e.to_string().replace('\n', " ");
            eprintln!("avp-hil: {msg}");
            ExitCode::from(code)
        }
    }
}
