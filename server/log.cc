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

constexpr size_t kMaxLoggedIdBytes = 256;
constexpr size_t kMaxLoggedMessageBytes = 4096;

}  // namespace

std::string LoggedField(absl::string_view s, size_t max_bytes) {
  // The escape can grow a byte to six (\u0001), so the bound is on the escaped text: the longest
  // prefix whose escape fits, cut at a UTF-8 character's start (JsonEscape passes bytes >= 0x80
  // through one for one; at most 3 bytes back, so invalid input is cut anywhere).
  if (s.size() * 6 <= max_bytes) return JsonEscape(s);  // fits escaped, whatever it holds
  size_t cut = 0, escaped = 0;
  for (; cut < s.size(); ++cut) {
    const size_t grows = JsonEscape(s.substr(cut, 1)).size();  // JsonEscape works byte by byte
    if (escaped + grows > max_bytes) break;
    escaped += grows;
  }
  if (cut == s.size()) return JsonEscape(s);
  for (int back = 0; back < 3 && cut > 0 && (static_cast<unsigned char>(s[cut]) & 0xC0) == 0x80;
       ++back) {
    --cut;
  }
  return absl::StrCat(JsonEscape(s.substr(0, cut)), "...(", s.size(), " bytes)");
}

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
      Timestamp(), e.code == 0 ? "info" : "warning", LoggedField(e.request_id, kMaxLoggedIdBytes),
      JsonEscape(e.rpc), LoggedField(e.site_id, kMaxLoggedIdBytes), StatusCodeName(e.code),
      e.duration_ms, LoggedField(e.peer, kMaxLoggedIdBytes));
  if (!e.principal.empty()) {
    absl::StrAppend(&line, ",\"principal\":\"", JsonEscape(e.principal), "\"");
  }
  if (!e.message.empty()) {
    absl::StrAppend(&line, ",\"message\":\"", LoggedField(e.message, kMaxLoggedMessageBytes), "\"");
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
