#include "server/log.h"

#include <unistd.h>

#include <random>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/time/clock.h"
#include "absl/time/time.h"
#include "core/json.h"

namespace roadcalib::server {
namespace {

std::string Timestamp() {
  return absl::FormatTime("%Y-%m-%dT%H:%M:%E3SZ", absl::Now(), absl::UTCTimeZone());
}

void WriteLine(const std::string& line) {
  // One write(2) per line so that lines of concurrent calls never interleave.
  ssize_t unused = ::write(STDERR_FILENO, line.data(), line.size());
  (void)unused;
}

// A field as logged: a request's own strings are bounded here, so that a caller cannot write
// megabytes of log per call (an unauthenticated GetSite with a 5 MB site id did). Cut at a UTF-8
// character's start, the length said.
std::string Clip(absl::string_view s, size_t max_bytes) {
  if (s.size() <= max_bytes) return std::string(s);
  size_t cut = max_bytes;
  // At most 3 bytes back: a UTF-8 character is at most 4 bytes (invalid input is cut anywhere).
  for (int back = 0; back < 3 && cut > 0 && (static_cast<unsigned char>(s[cut]) & 0xC0) == 0x80;
       ++back) {
    --cut;
  }
  return absl::StrCat(s.substr(0, cut), "...(", s.size(), " bytes)");
}

constexpr size_t kMaxLoggedIdBytes = 256;
constexpr size_t kMaxLoggedMessageBytes = 4096;

}  // namespace

std::string StatusCodeName(int code) {
  static const char* kNames[] = {"OK",
                                 "CANCELLED",
                                 "UNKNOWN",
                                 "INVALID_ARGUMENT",
                                 "DEADLINE_EXCEEDED",
                                 "NOT_FOUND",
                                 "ALREADY_EXISTS",
                                 "PERMISSION_DENIED",
                                 "RESOURCE_EXHAUSTED",
                                 "FAILED_PRECONDITION",
                                 "ABORTED",
                                 "OUT_OF_RANGE",
                                 "UNIMPLEMENTED",
                                 "INTERNAL",
                                 "UNAVAILABLE",
                                 "DATA_LOSS",
                                 "UNAUTHENTICATED"};
  if (code >= 0 && code < 17) return kNames[code];
  return absl::StrCat("CODE_", code);
}

void LogRpc(const RpcLogEntry& e) {
  std::string line = absl::StrFormat(
      "{\"ts\":\"%s\",\"level\":\"%s\",\"event\":\"rpc\",\"request_id\":\"%s\",\"rpc\":\"%s\","
      "\"site\":\"%s\",\"code\":\"%s\",\"duration_ms\":%.3f,\"peer\":\"%s\"",
      Timestamp(), e.code == 0 ? "info" : "warning",
      JsonEscape(Clip(e.request_id, kMaxLoggedIdBytes)), JsonEscape(e.rpc),
      JsonEscape(Clip(e.site_id, kMaxLoggedIdBytes)), StatusCodeName(e.code), e.duration_ms,
      JsonEscape(Clip(e.peer, kMaxLoggedIdBytes)));
  if (!e.principal.empty()) {
    absl::StrAppend(&line, ",\"principal\":\"", JsonEscape(e.principal), "\"");
  }
  if (!e.message.empty()) {
    absl::StrAppend(&line, ",\"message\":\"", JsonEscape(Clip(e.message, kMaxLoggedMessageBytes)),
                    "\"");
  }
  if (e.sampled_one_in > 1) absl::StrAppend(&line, ",\"sampled_one_in\":", e.sampled_one_in);
  line += "}\n";
  WriteLine(line);
}

void LogEvent(absl::string_view level, absl::string_view message) {
  WriteLine(
      absl::StrFormat("{\"ts\":\"%s\",\"level\":\"%s\",\"event\":\"server\",\"message\":\"%s\"}\n",
                      Timestamp(), JsonEscape(level), JsonEscape(message)));
}

std::string NewRequestId() {
  thread_local std::mt19937_64 rng(std::random_device{}());
  return absl::StrFormat("%016x", rng());
}

}  // namespace roadcalib::server
