#pragma once
// The command line of the project's binaries (the server, the simulator, the bench tools):
// abseil's flag parsing, except that a usage flag (--help, --helpfull, --helpshort, --helpon,
// --helpmatch, --version, --only_check_args) prints what abseil prints and exits 0. abseil's own
// ParseCommandLine exits 1 after --help, which scripts and container probes read as a failure.
// An unknown flag or a bad value still exits 1 with abseil's message.
#include <vector>

namespace roadcalib {

// Returns the positional arguments (argv[0] first), as absl::ParseCommandLine does.
std::vector<char*> ParseCommandLine(int argc, char* argv[]);

}  // namespace roadcalib
