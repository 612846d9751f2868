#pragma once
// Structured one-line JSON logs on stderr: one line per RPC (request id, RPC, site, status code,
// duration) and one per server event. Thread-safe; a line is written with a single write(2).
#include <cstddef>
#include <string>

#include "absl/strings/string_view.h"

namespace roadcalib::server {

struct RpcLogEntry {
  std::string request_id;
  std::string rpc;
  std::string site_id;
  std::string peer;
  // Who called (a token's Principal::name, "token#<line>"), for the audit of writes and deletes;
  // empty without authentication.
  std::string principal;
  int code = 0;  // grpc::StatusCode
  double duration_ms = 0;
  std::string message;     // the error message for a failed call
  int sampled_one_in = 1;  // this line stands for that many successful calls of its kind
};

void LogRpc(const RpcLogEntry& entry);
void LogEvent(absl::string_view level, absl::string_view message);

// A request's own string as a JSON string's contents: escaped, and at most max_bytes of escaped
// text, so that a caller cannot write megabytes of log per call (an unauthenticated GetSite with a
// 5 MB site id did). A longer field is cut at a UTF-8 character's start and its length said:
// "...(N bytes)".
std::string LoggedField(absl::string_view s, size_t max_bytes);

std::string NewRequestId();
std::string StatusCodeName(int code);  // "OK", "INVALID_ARGUMENT", ...

}  // namespace roadcalib::server
