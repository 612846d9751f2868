#include "core/command_line.h"

#include <cstdlib>
#include <iostream>

#include "absl/flags/internal/parse.h"
#include "absl/flags/internal/usage.h"
#include "absl/flags/usage.h"

namespace roadcalib {

// abseil's internal parse API (flags_internal, as in Debian 12's abseil 20220623): the public one
// exits on its own after the usage. A newer abseil's absl::ParseAbseilFlagsOnly does this publicly.
std::vector<char*> ParseCommandLine(int argc, char* argv[]) {
  namespace fi = absl::flags_internal;
  std::vector<char*> positional = fi::ParseCommandLineImpl(
      argc, argv, fi::ArgvListAction::kRemoveParsedArgs, fi::UsageFlagsAction::kIgnoreUsage,
      fi::OnUndefinedFlag::kAbortIfUndefined);
  // -1: no usage flag was given. Otherwise the usage was printed (abseil's code: 1 for help).
  if (fi::HandleUsageFlags(std::cout, absl::ProgramUsageMessage()) != -1) {
    std::cout.flush();
    std::exit(0);
  }
  return positional;
}

}  // namespace roadcalib
