<?xml version='1.0' encoding='utf-8'?>
<testsuites name="tiltup verify" tests="11" failures="0">
  <testsuite name="tiltup.verify.quick" tests="11" failures="0" errors="0" skipped="0">
    <properties>
      <property name="campaign_file" value="/work/main/verification/campaigns/quick.toml" />
      <property name="vehicle" value="reference" />
      <property name="controller" value="lqr" />
      <property name="root_seed" value="20261213" />
      <property name="trials" value="60" />
      <property name="failures" value="0" />
      <property name="confidence" value="0.95" />
      <property name="target_failure_rate" value="0.05" />
    </properties>
    <testcase classname="tiltup.verify.quick" name="handover_within" time="0">
      <properties>
        <property name="statement" value="handover to BALANCE within 6 s" />
        <property name="trials" value="60" />
        <property name="applicable" value="60" />
        <property name="failures" value="0" />
        <property name="worst_margin" value="0.294" />
        <property name="worst_trial" value="55" />
        <property name="failure_rate_upper" value="0.0487029" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="tilt_bound" time="0">
      <properties>
        <property name="statement" value="|θ| &lt; 10° for 2 s after the handover and never falls in BALANCE" />
        <property name="trials" value="60" />
        <property name="applicable" value="60" />
        <property name="failures" value="0" />
        <property name="worst_margin" value="0.118431" />
        <property name="worst_trial" value="20" />
        <property name="failure_rate_upper" value="0.0487029" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="command_jump" time="0">
      <properties>
        <property name="statement" value="command jump at the switch ≤ 10 % of the wheel torque limit" />
        <property name="trials" value="60" />
        <property name="applicable" value="60" />
        <property name="failures" value="0" />
        <property name="worst_margin" value="0.862261" />
        <property name="worst_trial" value="15" />
        <property name="failure_rate_upper" value="0.0487029" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="torque_rate" time="0">
      <properties>
        <property name="statement" value="torque rate within its limit for 200 ms after the switch" />
        <property name="trials" value="60" />
        <property name="applicable" value="60" />
        <property name="failures" value="0" />
        <property name="worst_margin" value="1e-09" />
        <property name="worst_trial" value="0" />
        <property name="failure_rate_upper" value="0.0487029" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="saturation" time="0">
      <properties>
        <property name="statement" value="unclipped command saturated ≤ 100 ms" />
        <property name="trials" value="60" />
        <property name="applicable" value="60" />
        <property name="failures" value="0" />
        <property name="worst_margin" value="1" />
        <property name="worst_trial" value="0" />
        <property name="failure_rate_upper" value="0.0487029" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="single_handover" time="0">
      <properties>
        <property name="statement" value="exactly one handover, no switch after a dwell &lt; 0.5 s" />
        <property name="trials" value="60" />
        <property name="applicable" value="60" />
        <property name="failures" value="0" />
        <property name="worst_margin" value="1" />
        <property name="worst_trial" value="0" />
        <property name="failure_rate_upper" value="0.0487029" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="settling" time="0">
      <properties>
        <property name="statement" value="settled within 2° within 1 s of the handover" />
        <property name="trials" value="60" />
        <property name="applicable" value="60" />
        <property name="failures" value="0" />
        <property name="worst_margin" value="0.802" />
        <property name="worst_trial" value="6" />
        <property name="failure_rate_upper" value="0.0487029" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="no_slip" time="0">
      <properties>
        <property name="statement" value="wheel slip in BALANCE ≤ 10 ms" />
        <property name="trials" value="60" />
        <property name="applicable" value="60" />
        <property name="failures" value="0" />
        <property name="worst_margin" value="1" />
        <property name="worst_trial" value="0" />
        <property name="failure_rate_upper" value="0.0487029" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="estimation_error" time="0">
      <properties>
        <property name="statement" value="|θ̂ − θ| at the switch &lt; 1°" />
        <property name="trials" value="60" />
        <property name="applicable" value="60" />
        <property name="failures" value="0" />
        <property name="worst_margin" value="0.9042" />
        <property name="worst_trial" value="36" />
        <property name="failure_rate_upper" value="0.0487029" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="simulation_valid" time="0">
      <properties>
        <property name="statement" value="the trial's simulation stayed finite (a blown-up run fails)" />
        <property name="trials" value="60" />
        <property name="applicable" value="60" />
        <property name="failures" value="0" />
        <property name="worst_margin" value="1" />
        <property name="worst_trial" value="0" />
        <property name="failure_rate_upper" value="0.0487029" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="trial_pass_rate" time="0">
      <properties>
        <property name="trials" value="60" />
        <property name="failures" value="0" />
        <property name="failure_rate_upper" value="0.0487029" />
        <property name="wilson_low" value="0" />
        <property name="wilson_high" value="0.0601719" />
      </properties>
    </testcase>
  </testsuite>
</testsuites>