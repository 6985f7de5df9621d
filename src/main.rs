//! The `koma` binary: parses the command line and hands over to [`koma::cli`].

fn main() -> std::process::ExitCode {
    koma::cli::main()
}
