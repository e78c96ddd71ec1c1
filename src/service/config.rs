//! Service configuration: flags with environment fallbacks.

/// `ablation-planner serve` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// Address to listen on.
    #[arg(long, env = "ABLATION_BIND", default_value = "127.0.0.1:8080")]
    pub bind: String,
}
