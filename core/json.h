#pragma once
// JSON string escaping for the hand-written JSON the project emits (log lines, reports,
// artifact parameters). Input: any bytes; output: the body of a JSON string (no quotes) with
// quote, backslash and control characters escaped. Bytes >= 0x80 pass through (UTF-8 stays UTF-8).
#include <string>

#include "absl/strings/string_view.h"

namespace roadcalib {

std::string JsonEscape(absl::string_view s);

}  // namespace roadcalib
