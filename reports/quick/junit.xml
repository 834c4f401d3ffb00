<?xml version='1.0' encoding='utf-8'?>
<testsuites name="tiltup verify" tests="11" failures="5">
  <testsuite name="tiltup.verify.quick" tests="11" failures="5" errors="0" skipped="0">
    <properties>
      <property name="campaign_file" value="/work/main/verification/campaigns/quick.toml" />
      <property name="vehicle" value="reference" />
      <property name="controller" value="lqr" />
      <property name="root_seed" value="20261213" />
      <property name="trials" value="60" />
      <property name="failures" value="2" />
      <property name="confidence" value="0.95" />
      <property name="target_failure_rate" value="0.05" />
    </properties>
    <testcase classname="tiltup.verify.quick" name="handover_within" time="0">
      <properties>
        <property name="statement" value="handover to BALANCE within 6 s" />
        <property name="trials" value="60" />
        <property name="applicable" value="60" />
        <property name="failures" value="2" />
        <property name="worst_margin" value="-1" />
        <property name="worst_trial" value="29" />
        <property name="failure_rate_upper" value="0.101236" />
      </properties>
      <failure message="handover_within: 2 of 60 trials fail; failure-rate upper bound 0.1012 at 95 % exceeds the target 0.05 (handover to BALANCE within 6 s)" type="RequirementNotMet">handover_within: 2 of 60 trials fail; failure-rate upper bound 0.1012 at 95 % exceeds the target 0.05 (handover to BALANCE within 6 s)</failure>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="tilt_bound" time="0">
      <properties>
        <property name="statement" value="|θ| &lt; 10° for 2 s after the handover and never falls in BALANCE" />
        <property name="trials" value="60" />
        <property name="applicable" value="59" />
        <property name="failures" value="0" />
        <property name="worst_margin" value="0.027991" />
        <property name="worst_trial" value="5" />
        <property name="failure_rate_upper" value="0.0487029" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="command_jump" time="0">
      <properties>
        <property name="statement" value="command jump at the switch ≤ 10 % of the wheel torque limit" />
        <property name="trials" value="60" />
        <property name="applicable" value="59" />
        <property name="failures" value="0" />
        <property name="worst_margin" value="0.861944" />
        <property name="worst_trial" value="42" />
        <property name="failure_rate_upper" value="0.0487029" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="torque_rate" time="0">
      <properties>
        <property name="statement" value="torque rate within its limit for 200 ms after the switch" />
        <property name="trials" value="60" />
        <property name="applicable" value="59" />
        <property name="failures" value="0" />
        <property name="worst_margin" value="1e-09" />
        <property name="worst_trial" value="3" />
        <property name="failure_rate_upper" value="0.0487029" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="saturation" time="0">
      <properties>
        <property name="statement" value="unclipped command saturated ≤ 100 ms" />
        <property name="trials" value="60" />
        <property name="applicable" value="60" />
        <property name="failures" value="1" />
        <property name="worst_margin" value="-1" />
        <property name="worst_trial" value="29" />
        <property name="failure_rate_upper" value="0.07664" />
      </properties>
      <failure message="saturation: 1 of 60 trials fail; failure-rate upper bound 0.07664 at 95 % exceeds the target 0.05 (unclipped command saturated ≤ 100 ms)" type="RequirementNotMet">saturation: 1 of 60 trials fail; failure-rate upper bound 0.07664 at 95 % exceeds the target 0.05 (unclipped command saturated ≤ 100 ms)</failure>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="single_handover" time="0">
      <properties>
        <property name="statement" value="exactly one handover, no switch after a dwell &lt; 0.5 s" />
        <property name="trials" value="60" />
        <property name="applicable" value="60" />
        <property name="failures" value="1" />
        <property name="worst_margin" value="-0.25" />
        <property name="worst_trial" value="29" />
        <property name="failure_rate_upper" value="0.07664" />
      </properties>
      <failure message="single_handover: 1 of 60 trials fail; failure-rate upper bound 0.07664 at 95 % exceeds the target 0.05 (exactly one handover, no switch after a dwell &lt; 0.5 s)" type="RequirementNotMet">single_handover: 1 of 60 trials fail; failure-rate upper bound 0.07664 at 95 % exceeds the target 0.05 (exactly one handover, no switch after a dwell &lt; 0.5 s)</failure>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="settling" time="0">
      <properties>
        <property name="statement" value="settled within 2° within 1 s of the handover" />
        <property name="trials" value="60" />
        <property name="applicable" value="59" />
        <property name="failures" value="0" />
        <property name="worst_margin" value="0.786" />
        <property name="worst_trial" value="8" />
        <property name="failure_rate_upper" value="0.0487029" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="no_slip" time="0">
      <properties>
        <property name="statement" value="wheel slip in BALANCE ≤ 10 ms" />
        <property name="trials" value="60" />
        <property name="applicable" value="59" />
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
        <property name="applicable" value="59" />
        <property name="failures" value="0" />
        <property name="worst_margin" value="0.888418" />
        <property name="worst_trial" value="8" />
        <property name="failure_rate_upper" value="0.0487029" />
      </properties>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="simulation_valid" time="0">
      <properties>
        <property name="statement" value="the trial's simulation stayed finite (a blown-up run fails)" />
        <property name="trials" value="60" />
        <property name="applicable" value="60" />
        <property name="failures" value="1" />
        <property name="worst_margin" value="-1" />
        <property name="worst_trial" value="29" />
        <property name="failure_rate_upper" value="0.07664" />
      </properties>
      <failure message="simulation_valid: 1 of 60 trials fail; failure-rate upper bound 0.07664 at 95 % exceeds the target 0.05 (the trial's simulation stayed finite (a blown-up run fails))" type="RequirementNotMet">simulation_valid: 1 of 60 trials fail; failure-rate upper bound 0.07664 at 95 % exceeds the target 0.05 (the trial's simulation stayed finite (a blown-up run fails))</failure>
    </testcase>
    <testcase classname="tiltup.verify.quick" name="trial_pass_rate" time="0">
      <properties>
        <property name="trials" value="60" />
        <property name="failures" value="2" />
        <property name="failure_rate_upper" value="0.101236" />
        <property name="wilson_low" value="0.00918932" />
        <property name="wilson_high" value="0.113638" />
      </properties>
      <failure message="2 of 60 trials fail; upper bound 0.1012 at 95 % exceeds the target 0.05; 124 trials with at most 2 failures would be needed" type="RequirementNotMet">2 of 60 trials fail; upper bound 0.1012 at 95 % exceeds the target 0.05; 124 trials with at most 2 failures would be needed</failure>
    </testcase>
  </testsuite>
</testsuites>