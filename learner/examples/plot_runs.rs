//! One PNG of several runs' evaluation curves.
//! `cargo run --release -p delayrl-learner --example plot_runs -- OUT.png TITLE LABEL=RUN_DIR...`

use std::path::Path;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (out, title) = (&args[0], &args[1]);
    let series: Vec<delayrl_learner::plot::Series> = args[2..]
        .iter()
        .filter_map(|a| {
            let (label, dir) = a.split_once('=')?;
            let rows =
                delayrl_learner::plot::read_curve(&Path::new(dir).join("metrics.csv")).ok()?;
            Some((label.to_owned(), rows))
        })
        .collect();
    delayrl_learner::plot::learning_curves(&series, Path::new(out), title).unwrap_or_else(|e| {
        eprintln!("error: {e}");
        std::process::exit(1)
    });
}
