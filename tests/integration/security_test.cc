// TLS, mTLS and token scopes against the real server binary, with certificates generated here by
// the openssl command (a CA, a server certificate for 127.0.0.1, a client certificate, and a
// second CA nobody trusts).
#include <signal.h>

#include <algorithm>
#include <array>
#include <chrono>
#include <filesystem>
#include <fstream>
#include <string>
#include <thread>
#include <vector>

#include "absl/strings/match.h"
#include "absl/strings/str_split.h"
#include "client/cli.h"
#include "client/client.h"
#include "core/simulator.h"
#include "gtest/gtest.h"
#include "tests/integration/server_process.h"

namespace roadcalib::testing {
namespace {

namespace fs = std::filesystem;

bool Openssl(const std::vector<std::string>& args) {
  std::vector<std::string> argv = {"/usr/bin/openssl"};
  argv.insert(argv.end(), args.begin(), args.end());
  const CommandResult r = RunCommand(argv);
  if (r.exit_code != 0) std::cerr << r.err;
  return r.exit_code == 0;
}

// CA `name` (ca.pem, ca.key) in dir.
bool MakeCa(const std::string& dir, const std::string& name) {
  return Openssl({"req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj",
                  "/CN=" + name, "-keyout", dir + "/" + name + ".key", "-out",
                  dir + "/" + name + ".pem"});
}

// A certificate signed by CA `ca`, with subjectAltName `san` (may be empty).
bool MakeCert(const std::string& dir, const std::string& ca, const std::string& name,
              const std::string& san) {
  const std::string ext = dir + "/" + name + ".ext";
  std::ofstream(ext) << (san.empty() ? "basicConstraints=CA:FALSE\n"
                                     : "subjectAltName=" + san + "\nbasicConstraints=CA:FALSE\n");
  return Openssl({"req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=" + name, "-keyout",
                  dir + "/" + name + ".key", "-out", dir + "/" + name + ".csr"}) &&
         Openssl({"x509", "-req", "-in", dir + "/" + name + ".csr", "-CA", dir + "/" + ca + ".pem",
                  "-CAkey", dir + "/" + ca + ".key", "-CAcreateserial", "-days", "2", "-extfile",
                  ext, "-out", dir + "/" + name + ".pem"});
}

class SecurityTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new std::string(MakeTempDir("rc_security"));
    const std::string& d = *dir_;
    ok_ = MakeCa(d, "ca") && MakeCa(d, "rogue") &&
          MakeCert(d, "ca", "server", "IP:127.0.0.1,DNS:localhost") &&
          MakeCert(d, "ca", "client", "") && MakeCert(d, "rogue", "intruder", "");
    std::ofstream(d + "/tokens") << "# token scopes sites\n"
                                 << "admin-0123456789abcdef calibrate,query *\n"
                                 << "reader-0123456789abcdef query\n"
                                 << "site-a-0123456789abcdef calibrate,query site-a\n"
                                 << "ops-0123456789abcdef admin\n"
                                 << "writer-0123456789abcdef calibrate\n";
  }
  static void TearDownTestSuite() {
    fs::remove_all(*dir_);
    delete dir_;
  }

  static absl::StatusOr<std::unique_ptr<client::Client>> Connect(ServerProcess& s,
                                                                 const std::string& token,
                                                                 bool tls = true,
                                                                 const std::string& cert = "") {
    client::ClientOptions o;
    o.target = "localhost:" + std::to_string(s.port());
    if (tls) o.tls_ca_file = *dir_ + "/ca.pem";
    if (!cert.empty()) {
      o.tls_cert_file = *dir_ + "/" + cert + ".pem";
      o.tls_key_file = *dir_ + "/" + cert + ".key";
    }
    o.token = token;
    o.read_deadline_s = 5;
    return client::Client::Connect(o);
  }

  static absl::StatusCode PutSite(client::Client& c, const std::string& site) {
    v1::PutSiteRequest req;
    req.mutable_site()->set_site_id(site);
    return c.PutSite(req).status().code();
  }

  static std::string* dir_;
  static bool ok_;
};
std::string* SecurityTest::dir_ = nullptr;
bool SecurityTest::ok_ = false;

TEST_F(SecurityTest, TlsWithTokenScopesAndSites) {
  ASSERT_TRUE(ok_) << "certificate generation failed";
  ServerProcess server;
  const std::string& d = *dir_;
  ASSERT_TRUE(
      server.Start(d + "/registry-tls", {"--tls_cert_file", d + "/server.pem", "--tls_key_file",
                                         d + "/server.key", "--tokens_file", d + "/tokens"}))
      << server.log();
  auto admin = Connect(server, "admin-0123456789abcdef");
  ASSERT_TRUE(admin.ok());
  ASSERT_TRUE((*admin)->WaitForReady(10).ok()) << server.log();
  EXPECT_EQ(PutSite(**admin, "site-a"), absl::StatusCode::kOk);
  EXPECT_EQ(PutSite(**admin, "site-b"), absl::StatusCode::kOk);
  // The log says who wrote (the token's line, never the secret), as an audit trail.
  EXPECT_NE(server.log().find("\"rpc\":\"PutSite\",\"site\":\"site-b\",\"code\":\"OK\""),
            std::string::npos)
      << server.log();
  EXPECT_NE(server.log().find("\"principal\":\"token#2\""), std::string::npos) << server.log();
  EXPECT_EQ(server.log().find("admin-0123456789abcdef"), std::string::npos) << server.log();

  // No token, an unknown token: UNAUTHENTICATED. Health needs none (probes).
  auto anonymous = Connect(server, "");
  EXPECT_EQ(PutSite(**anonymous, "site-a"), absl::StatusCode::kUnauthenticated);
  v1::GetSiteRequest get;
  get.set_site_id("site-a");
  EXPECT_EQ((*anonymous)->GetSite(get).status().code(), absl::StatusCode::kUnauthenticated);
  auto healthy = (*anonymous)->Healthy();
  ASSERT_TRUE(healthy.ok()) << healthy.status();
  EXPECT_TRUE(*healthy);
  auto stranger = Connect(server, "guess-0123456789abcdef");
  EXPECT_EQ(PutSite(**stranger, "site-a"), absl::StatusCode::kUnauthenticated);

  // The reader queries but cannot write: PERMISSION_DENIED naming the scope.
  auto reader = Connect(server, "reader-0123456789abcdef");
  EXPECT_TRUE((*reader)->GetSite(get).ok());
  v1::PutSiteRequest put;
  put.mutable_site()->set_site_id("site-a");
  auto denied = (*reader)->PutSite(put);
  EXPECT_EQ(denied.status().code(), absl::StatusCode::kPermissionDenied);
  EXPECT_NE(denied.status().message().find("'calibrate' scope"), std::string::npos)
      << denied.status();

  // A site-restricted token: its site only, and ListSites shows only it.
  auto site_a = Connect(server, "site-a-0123456789abcdef");
  EXPECT_EQ(PutSite(**site_a, "site-a"), absl::StatusCode::kOk);
  EXPECT_EQ(PutSite(**site_a, "site-b"), absl::StatusCode::kPermissionDenied);
  get.set_site_id("site-b");
  EXPECT_EQ((*site_a)->GetSite(get).status().code(), absl::StatusCode::kPermissionDenied);
  auto listed = (*site_a)->ListSites(v1::ListSitesRequest());
  ASSERT_TRUE(listed.ok()) << listed.status();
  ASSERT_EQ(listed->sites_size(), 1);
  EXPECT_EQ(listed->sites(0).site_id(), "site-a");
  auto all = (*admin)->ListSites(v1::ListSitesRequest());
  ASSERT_TRUE(all.ok());
  EXPECT_EQ(all->sites_size(), 2);

  // A plaintext client cannot talk to the TLS port; nor one that trusts another CA.
  auto plain = Connect(server, "admin-0123456789abcdef", /*tls=*/false);
  EXPECT_EQ(PutSite(**plain, "site-a"), absl::StatusCode::kUnavailable);
  client::ClientOptions rogue;
  rogue.target = "localhost:" + std::to_string(server.port());
  rogue.tls_ca_file = d + "/rogue.pem";
  rogue.token = "admin-0123456789abcdef";
  rogue.read_deadline_s = 5;
  auto wrong_ca = client::Client::Connect(rogue);
  EXPECT_EQ(PutSite(**wrong_ca, "site-a"), absl::StatusCode::kUnavailable);
  // gRPC core's own complaint about those handshakes is one of the log's JSON lines, as every
  // other line is.
  const std::string log = server.log();
  EXPECT_NE(log.find("\"message\":\"grpc: "), std::string::npos) << log;
  for (absl::string_view line : absl::StrSplit(log, '\n', absl::SkipEmpty())) {
    EXPECT_TRUE(absl::StartsWith(line, "{\"ts\":")) << line;
  }

  // The CLI takes the same credentials.
  auto sites_with_token = [&](const std::string& token) {
    return RunCommand({BinDir() + "/roadcalib", "sites", "--server",
                       "localhost:" + std::to_string(server.port()), "--tls_ca", d + "/ca.pem",
                       "--token", token});
  };
  CommandResult cli = sites_with_token("reader-0123456789abcdef");
  EXPECT_EQ(cli.exit_code, 0) << cli.err;
  EXPECT_NE(cli.out.find("site-b"), std::string::npos) << cli.out;
  // Refused, it prints the error alone: no table header on stdout.
  CommandResult refused = sites_with_token("wrong-0123456789abcdef");
  EXPECT_NE(refused.exit_code, 0);
  EXPECT_EQ(refused.out, "");
  EXPECT_NE(refused.err.find("unknown token"), std::string::npos) << refused.err;
  // A token read from a file written on Windows ends in "\r": trimmed, as the server trims its
  // own file (gRPC would abort the process on it in a header). One with a control character
  // inside is refused before any call.
  CommandResult crlf = sites_with_token("reader-0123456789abcdef\r\n");
  EXPECT_EQ(crlf.exit_code, 0) << crlf.err;
  EXPECT_NE(crlf.out.find("site-b"), std::string::npos) << crlf.out;
  CommandResult inner = sites_with_token("reader-0123\r456789abcdef");
  EXPECT_EQ(inner.exit_code, 1) << inner.err;
  EXPECT_NE(inner.err.find("token: character 12 is 0x0d, not a printable ASCII character"),
            std::string::npos)
      << inner.err;
  // Retention with an admin-only token, as the prune CronJob's: it walks the sites it is given.
  CommandResult prune = RunCommand({BinDir() + "/roadcalib", "prune", "--server",
                                    "localhost:" + std::to_string(server.port()), "--tls_ca",
                                    d + "/ca.pem", "--token", "ops-0123456789abcdef",
                                    "--keep_versions", "1", "--trash_min_age_days", "30"});
  EXPECT_EQ(prune.exit_code, 0) << prune.err;
  EXPECT_NE(prune.out.find("of 2 sites"), std::string::npos) << prune.out;
  EXPECT_NE(prune.out.find("trash: removed 0 deleted sites"), std::string::npos) << prune.out;
  // batch reads each site before it calibrates it: a token that may not read is refused there,
  // before anything is published, and says which scopes batch needs.
  // A bundle that calibrates (the simulator's): without the check, batch would publish it.
  SimulatorOptions sim;
  sim.seed = 3;
  sim.site_id = "writer-site";
  ASSERT_TRUE(WriteSimulatedSite(sim, d + "/bundles/writer-site").ok());
  CommandResult batch = RunCommand(
      {BinDir() + "/roadcalib", "batch", "--server", "localhost:" + std::to_string(server.port()),
       "--tls_ca", d + "/ca.pem", "--token", "writer-0123456789abcdef", "--bundles", d + "/bundles",
       "--report", d + "/batch-report.json"});
  EXPECT_EQ(batch.exit_code, 1) << batch.err;
  EXPECT_NE(batch.out.find("its token needs the 'calibrate' and 'query' scopes, for this site); "
                           "nothing was published"),
            std::string::npos)
      << batch.out;
  // calibrate of a bundle with queries (located after the chain) checks the same first.
  CommandResult calibrate =
      RunCommand({BinDir() + "/roadcalib", "calibrate", "--server",
                  "localhost:" + std::to_string(server.port()), "--tls_ca", d + "/ca.pem",
                  "--token", "writer-0123456789abcdef", "--bundle", d + "/bundles/writer-site"});
  EXPECT_EQ(calibrate.exit_code, 1) << calibrate.err;
  EXPECT_NE(calibrate.err.find("needs the 'query' scope as well as 'calibrate'); nothing was "
                               "published"),
            std::string::npos)
      << calibrate.err;
  all = (*admin)->ListSites(v1::ListSitesRequest());
  ASSERT_TRUE(all.ok());
  EXPECT_EQ(all->sites_size(), 2);  // writer-site was not created
  // A bad tokens file stops the server at start-up, naming the line.
  std::ofstream(d + "/bad-tokens") << "short calibrate\n";
  ServerProcess bad;
  EXPECT_FALSE(bad.Start(d + "/registry-bad", {"--tokens_file", d + "/bad-tokens"}));
  EXPECT_NE(bad.log().find("line 1"), std::string::npos) << bad.log();
}

// Tokens rotate without a restart: the server loads its tokens file again when it changes (a
// Kubernetes Secret's update swaps the file) or on SIGHUP. A file that does not load leaves the
// previous tokens in force, and says so.
TEST_F(SecurityTest, TokensRotateWithoutARestart) {
  const std::string& d = *dir_;
  const std::string file = d + "/rotating-tokens";
  const auto write = [&](const std::string& text) {  // as a Secret's update does: a new file
    std::ofstream(file + ".new") << text;
    fs::permissions(file + ".new", fs::perms(0644));  // readable by others: warned of
    fs::rename(file + ".new", file);
  };
  write("old-0123456789abcdef calibrate,query\n");
  ServerProcess server;
  ASSERT_TRUE(server.Start(d + "/registry-rotate", {"--tokens_file", file})) << server.log();
  const auto count = [&](const std::string& what) {
    const std::string log = server.log();
    int n = 0;
    for (size_t at = log.find(what); at != std::string::npos; at = log.find(what, at + 1)) ++n;
    return n;
  };
  const auto await = [&](const std::string& what, int n) {
    for (int i = 0; i < 100 && count(what) < n; ++i) {
      std::this_thread::sleep_for(std::chrono::milliseconds(100));
    }
    return count(what) >= n;
  };
  auto old_token = Connect(server, "old-0123456789abcdef", /*tls=*/false);
  auto new_token = Connect(server, "new-0123456789abcdef", /*tls=*/false);
  ASSERT_TRUE(old_token.ok() && new_token.ok());
  ASSERT_TRUE((*old_token)->WaitForReady(10).ok()) << server.log();
  EXPECT_EQ(PutSite(**old_token, "site-r"), absl::StatusCode::kOk);
  EXPECT_EQ(PutSite(**new_token, "site-r"), absl::StatusCode::kUnauthenticated);

  write("new-0123456789abcdef calibrate,query\n");
  ASSERT_TRUE(await("reloaded: 1 token(s)", 1)) << server.log();
  EXPECT_GE(count("is open to every user (mode 0644)"), 2) << server.log();  // start, reload
  EXPECT_EQ(PutSite(**old_token, "site-r"), absl::StatusCode::kUnauthenticated);
  EXPECT_EQ(PutSite(**new_token, "site-r"), absl::StatusCode::kOk);

  // A mistake in the new file: the tokens in force stay, and the log names the line.
  write("new-0123456789abcdef calibrate,qurey\n");
  ASSERT_TRUE(await("not reloaded, the previous tokens stay in force", 1)) << server.log();
  EXPECT_NE(server.log().find("unknown scope 'qurey'"), std::string::npos) << server.log();
  EXPECT_EQ(PutSite(**new_token, "site-r"), absl::StatusCode::kOk);
  // Reported once, not at every tick of the watch.
  std::this_thread::sleep_for(std::chrono::milliseconds(2500));
  EXPECT_EQ(count("not reloaded"), 1) << server.log();

  // SIGHUP loads the file again even when it has not changed since.
  write("new-0123456789abcdef calibrate,query\nold-0123456789abcdef query\n");
  ASSERT_TRUE(await("reloaded: 2 token(s)", 1)) << server.log();
  ASSERT_EQ(::kill(server.pid(), SIGHUP), 0);
  ASSERT_TRUE(await("reloaded on SIGHUP: 2 token(s)", 1)) << server.log();
  EXPECT_EQ(PutSite(**old_token, "site-r"), absl::StatusCode::kPermissionDenied);  // query only
  v1::GetSiteRequest get;
  get.set_site_id("site-r");
  EXPECT_TRUE((*old_token)->GetSite(get).ok());
  EXPECT_EQ(server.Stop(), 0) << server.log();
}

// What an unauthenticated caller sends is bounded in the log (a 5 MB site id used to make a 5 MB
// log line), and a start refused for its tokens file leaves no registry behind.
TEST_F(SecurityTest, UnauthenticatedCallsCannotFloodTheLog) {
  const std::string& d = *dir_;
  ServerProcess server;
  ASSERT_TRUE(server.Start(d + "/registry-flood", {"--tokens_file", d + "/tokens"}))
      << server.log();
  auto anonymous = Connect(server, "", /*tls=*/false);
  ASSERT_TRUE(anonymous.ok());
  ASSERT_TRUE((*anonymous)->WaitForReady(10).ok()) << server.log();
  EXPECT_EQ(PutSite(**anonymous, std::string(1 << 20, 's')), absl::StatusCode::kUnauthenticated);
  const std::string log = server.log();
  size_t longest = 0;
  for (absl::string_view line : absl::StrSplit(log, '\n')) longest = std::max(longest, line.size());
  EXPECT_LT(longest, 8192u) << log.substr(0, 2000);
  EXPECT_NE(log.find("...(1048576 bytes)"), std::string::npos) << log.substr(0, 2000);

  std::ofstream(d + "/no-tokens") << "# nothing but a comment\n";
  ServerProcess refused;
  EXPECT_FALSE(refused.Start(d + "/registry-never", {"--tokens_file", d + "/no-tokens"}));
  EXPECT_FALSE(fs::exists(d + "/registry-never/FORMAT")) << refused.log();
}

// A key that is not the certificate's, or a file that is not PEM, stops the server naming the
// file (gRPC alone fails the bind, which read as "address in use").
TEST_F(SecurityTest, ABadCertificateOrKeyIsNamed) {
  ASSERT_TRUE(ok_) << "certificate generation failed";
  const std::string& d = *dir_;
  for (const auto& [cert, key, message] : std::vector<std::array<std::string, 3>>{
           {"server.pem", "client.key", "--tls_key_file: the key does not belong to"},
           {"tokens", "server.key", "--tls_cert_file: not a PEM certificate"},
           {"server.pem", "tokens", "--tls_key_file: not a PEM private key"}}) {
    ServerProcess server;
    EXPECT_FALSE(server.Start(d + "/registry-badtls", {"--tls_cert_file", d + "/" + cert,
                                                       "--tls_key_file", d + "/" + key}));
    EXPECT_NE(server.log().find(message), std::string::npos)
        << cert << " " << key << ": " << server.log();
    EXPECT_EQ(server.log().find("cannot listen"), std::string::npos) << server.log();
  }
}

TEST_F(SecurityTest, MutualTlsNeedsAClientCertificateFromTheTrustedCa) {
  ASSERT_TRUE(ok_) << "certificate generation failed";
  ServerProcess server;
  const std::string& d = *dir_;
  ASSERT_TRUE(server.Start(d + "/registry-mtls",
                           {"--tls_cert_file", d + "/server.pem", "--tls_key_file",
                            d + "/server.key", "--tls_client_ca_file", d + "/ca.pem"}))
      << server.log();
  auto with_cert = Connect(server, "", true, "client");
  ASSERT_TRUE(with_cert.ok());
  ASSERT_TRUE((*with_cert)->WaitForReady(10).ok()) << server.log();
  EXPECT_EQ(PutSite(**with_cert, "site-m"), absl::StatusCode::kOk);
  auto without = Connect(server, "", true);
  EXPECT_EQ(PutSite(**without, "site-m"), absl::StatusCode::kUnavailable);
  auto intruder =
      Connect(server, "", true, "intruder");  // signed by a CA the server does not trust
  EXPECT_EQ(PutSite(**intruder, "site-m"), absl::StatusCode::kUnavailable);
  // A certificate without a CA would leave the channel plaintext: refused before connecting.
  auto plaintext_with_cert = Connect(server, "", false, "client");
  ASSERT_FALSE(plaintext_with_cert.ok());
  EXPECT_EQ(plaintext_with_cert.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(plaintext_with_cert.status().message().find("needs tls_ca_file"), std::string::npos)
      << plaintext_with_cert.status();
}

}  // namespace
}  // namespace roadcalib::testing
