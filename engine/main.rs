//! The `seqrun` binary: everything lives in the library's `cli` module.

fn main() -> std::process::ExitCode {
    seqrun::cli::main()
}
