<?xml version='1.0' encoding='utf-8'?>
<testsuites name="tiltup verify" tests="11" failures="0">
  <testsuite name="tiltup.verify.default" tests="11" failures="0" errors="0" skipped="0">
    <properties>
      <property name="campaign_file" value="/work/main/verification/campaigns/default.toml" />
      <property name="vehicle" value="reference" />
      <property name="controller" value="lqr" />
      <property name="root_seed" value="20261213" />
      <property name="trials" value="1000" />
      <property name="failures" value="15" />
      <property name="confidence" value="0.95" />
      <property name="target_failure_rate" value="0.05" />
    </properties>
    <testcase classname="tiltup.verify.default" name="handover_within" time="0">
      <properties>
        <property name="statement" value="handover to BALANCE within 14 s" />
        <property name="trials" value="1000" />
        <property name="applicable" value="1000" />
        <property name="failures" value="13" />
        <property name="worst_margin" value="-1" />
        <property name="worst_trial" value="78" />
        <property name="failure_rate_upper" value="0.0205893" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.default" name="tilt_bound" time="0">
      <properties>
        <property name="statement" value="|θ| &lt; 10° for 2 s after the handover and never falls in BALANCE" />
        <property name="trials" value="1000" />
        <property name="applicable" value="992" />
        <property name="failures" value="4" />
        <property name="worst_margin" value="-1" />
        <property name="worst_trial" value="3" />
        <property name="failure_rate_upper" value="0.00912995" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.default" name="command_jump" time="0">
      <properties>
        <property name="statement" value="command jump at the switch ≤ 10 % of the wheel torque limit" />
        <property name="trials" value="1000" />
        <property name="applicable" value="992" />
        <property name="failures" value="0" />
        <property name="worst_margin" value="0.789934" />
        <property name="worst_trial" value="517" />
        <property name="failure_rate_upper" value="0.00299125" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.default" name="torque_rate" time="0">
      <properties>
        <property name="statement" value="torque rate within its limit for 200 ms after the switch" />
        <property name="trials" value="1000" />
        <property name="applicable" value="992" />
        <property name="failures" value="0" />
        <property name="worst_margin" value="1e-09" />
        <property name="worst_trial" value="43" />
        <property name="failure_rate_upper" value="0.00299125" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.default" name="saturation" time="0">
      <properties>
        <property name="statement" value="unclipped command saturated ≤ 100 ms" />
        <property name="trials" value="1000" />
        <property name="applicable" value="1000" />
        <property name="failures" value="9" />
        <property name="worst_margin" value="-1" />
        <property name="worst_trial" value="78" />
        <property name="failure_rate_upper" value="0.0156526" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.default" name="single_handover" time="0">
      <properties>
        <property name="statement" value="exactly one handover, no switch after a dwell &lt; 0.5 s" />
        <property name="trials" value="1000" />
        <property name="applicable" value="1000" />
        <property name="failures" value="8" />
        <property name="worst_margin" value="-0.25" />
        <property name="worst_trial" value="78" />
        <property name="failure_rate_upper" value="0.0143882" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.default" name="settling" time="0">
      <properties>
        <property name="statement" value="settled within 2° within 1 s of the handover" />
        <property name="trials" value="1000" />
        <property name="applicable" value="992" />
        <property name="failures" value="4" />
        <property name="worst_margin" value="-1" />
        <property name="worst_trial" value="3" />
        <property name="failure_rate_upper" value="0.00912995" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.default" name="no_slip" time="0">
      <properties>
        <property name="statement" value="wheel slip in BALANCE ≤ 10 ms" />
        <property name="trials" value="1000" />
        <property name="applicable" value="992" />
        <property name="failures" value="1" />
        <property name="worst_margin" value="-1" />
        <property name="worst_trial" value="517" />
        <property name="failure_rate_upper" value="0.00473499" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.default" name="estimation_error" time="0">
      <properties>
        <property name="statement" value="|θ̂ − θ| at the switch &lt; 1°" />
        <property name="trials" value="1000" />
        <property name="applicable" value="992" />
        <property name="failures" value="4" />
        <property name="worst_margin" value="-1" />
        <property name="worst_trial" value="3" />
        <property name="failure_rate_upper" value="0.00912995" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.default" name="simulation_valid" time="0">
      <properties>
        <property name="statement" value="the trial's simulation stayed finite (a blown-up run fails)" />
        <property name="trials" value="1000" />
        <property name="applicable" value="1000" />
        <property name="failures" value="1" />
        <property name="worst_margin" value="-1" />
        <property name="worst_trial" value="497" />
        <property name="failure_rate_upper" value="0.00473499" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.default" name="trial_pass_rate" time="0">
      <properties>
        <property name="trials" value="1000" />
        <property name="failures" value="15" />
        <property name="failure_rate_upper" value="0.0230035" />
        <property name="wilson_low" value="0.00911098" />
        <property name="wilson_high" value="0.024601" />
      </properties>
    </testcase>
  </testsuite>
</testsuites>