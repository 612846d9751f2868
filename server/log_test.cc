#include "server/log.h"

#include <string>

#include "core/json.h"
#include "gtest/gtest.h"

namespace roadcalib::server {
namespace {

TEST(LoggedFieldTest, AShortFieldIsItsEscape) {
  EXPECT_EQ(LoggedField("site-1", 256), "site-1");
  EXPECT_EQ(LoggedField("a\"b\\c\n\x01", 256), JsonEscape("a\"b\\c\n\x01"));
  EXPECT_EQ(LoggedField("", 256), "");
}

// The bound holds for the escaped text, which control bytes grow sixfold: 4096 of them escape
// to 24 KB when the field is cut before the escape.
TEST(LoggedFieldTest, TheBoundIsOnTheEscapedText) {
  const std::string controls(1 << 20, '\x01');
  const std::string logged = LoggedField(controls, 4096);
  const std::string suffix = "...(1048576 bytes)";
  ASSERT_GT(logged.size(), suffix.size());
  EXPECT_EQ(logged.substr(logged.size() - suffix.size()), suffix);
  const std::string kept = logged.substr(0, logged.size() - suffix.size());
  EXPECT_LE(kept.size(), 4096u);
  EXPECT_GT(kept.size(), 4096u - 6);  // as many whole escapes as fit
  EXPECT_EQ(kept, JsonEscape(std::string(kept.size() / 6, '\x01')));
  // Plain bytes: exactly the bound.
  EXPECT_EQ(LoggedField(std::string(5000, 's'), 4096), std::string(4096, 's') + "...(5000 bytes)");
  // An escape that would straddle the bound is left out whole.
  EXPECT_EQ(LoggedField(std::string(4095, 's') + "\"tail", 4096),
            std::string(4095, 's') + "...(4100 bytes)");
}

TEST(LoggedFieldTest, CutsAtACharactersStart) {
  // "é" is two bytes (C3 A9): a cut between them backs off to before it.
  std::string s(255, 'a');
  s += "\xC3\xA9";
  s += std::string(100, 'b');
  EXPECT_EQ(LoggedField(s, 256), std::string(255, 'a') + "...(357 bytes)");
  // Bytes that are no UTF-8 are cut after at most three steps back.
  const std::string continuation(1000, '\x80');
  EXPECT_EQ(LoggedField(continuation, 256), std::string(253, '\x80') + "...(1000 bytes)");
}

}  // namespace
}  // namespace roadcalib::server
