fn main() {
    std::process::exit(nvs::cli::main());
}
