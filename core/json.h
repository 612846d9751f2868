#pragma once
// JSON string escaping for the hand-written JSON the project emits (log lines, reports,
// artifact parameters). Input: UTF-8 text; output: the body of a JSON string (no quotes) with
// quote, backslash and control characters escaped. Bytes >= 0x80 pass through unchanged, so
// invalid UTF-8 in stays invalid out.
#include <string>

#include "absl/strings/string_view.h"

namespace roadcalib {

std::string JsonEscape(absl::string_view s);

}  // namespace roadcalib
